//! Bounded fuzzing of what arrives from outside (issue 13): MAVLink frame
//! intake and signature checks, the SSC-32 reply parser, the configuration,
//! trajectory and parameter-file parsers. Random and mutated inputs, seeded
//! by proptest (a few thousand cases each, seconds in all): no panic, and
//! what comes out is well formed. (cargo-fuzz needs a nightly toolchain,
//! which this machine lacks.) The command handlers are fuzzed in
//! `src/flight/cmd/tests.rs`, the emulator's parsers in the SITL crate.

use aeromanip::config::Config;
use aeromanip::mav::dialect::*;
use aeromanip::mav::frame::{encode_frame, FrameSplitter, RawFrame};
use aeromanip::mav::signing::{Policy, ReplayTable, SigningKey, Verifier};
use aeromanip::mav::{status_text, MavHeader, MavMessage};
use proptest::prelude::*;

fn frame(sys: u8, seq: u8, text: &str) -> RawFrame {
    encode_frame(
        MavHeader {
            system_id: sys.into(),
            component_id: 190,
            sequence: seq,
        },
        &status_text(MavSeverity::MAV_SEVERITY_INFO, text),
    )
}

/// A frame taken in must come out the same from a fresh splitter, and decode or not without a panic.
fn well_formed(f: &RawFrame) -> Result<(), TestCaseError> {
    let again = FrameSplitter::default().push_datagram(&f.bytes);
    prop_assert_eq!(again.len(), 1);
    prop_assert_eq!(&again[0], f);
    let _ = f.decode();
    Ok(())
}

/// Seeded: the same cases on every run and machine. The long run sets
/// `AEROMANIP_FUZZ_CASES` (cases per target) and `AEROMANIP_FUZZ_SEED`
/// (docs/reliability.md, "Fuzzing").
fn seeded(cases: u32) -> ProptestConfig {
    let env = |name: &str| std::env::var(name).ok().and_then(|v| v.parse::<u64>().ok());
    ProptestConfig {
        cases: env("AEROMANIP_FUZZ_CASES").map_or(cases, |n| n.min(u64::from(u32::MAX)) as u32),
        rng_seed: proptest::test_runner::RngSeed::Fixed(
            env("AEROMANIP_FUZZ_SEED").unwrap_or(20_261_220),
        ),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

proptest! {
    #![proptest_config(seeded(3000))]

    #[test]
    fn random_bytes_never_panic_the_frame_intake(bytes in proptest::collection::vec(any::<u8>(), 0..700)) {
        let mut d = FrameSplitter::default();
        for f in d.push_datagram(&bytes) {
            well_formed(&f)?;
        }
        let mut s = FrameSplitter::default();
        for chunk in bytes.chunks(7) {
            for f in s.push_stream(chunk) {
                well_formed(&f)?;
            }
        }
    }

    #[test]
    fn mutated_frames_are_dropped_or_taken_whole(
        text in "[a-z ]{0,40}",
        flips in proptest::collection::vec((any::<usize>(), 1u8..=255), 1..4),
        seq in any::<u8>(),
    ) {
        let mut b = frame(255, seq, &text).bytes;
        let clean = b.clone();
        for (i, x) in &flips {
            let n = b.len();
            b[i % n] ^= x;
        }
        let got = FrameSplitter::default().push_datagram(&b);
        for f in &got {
            well_formed(f)?;
        }
        if b == clean {
            prop_assert_eq!(got.len(), 1);
        }
    }

    #[test]
    fn a_signed_frame_verifies_only_unchanged(
        text in "[a-z]{0,30}",
        at in any::<usize>(),
        x in 1u8..=255,
        ts in 1u64..(1 << 40),
    ) {
        let k = SigningKey::from_passphrase("fuzz");
        let s = k.sign(&frame(255, 1, &text), 3, ts);
        prop_assert!(k.verifies(&s));
        // One byte changed anywhere, taken in as the daemon does (splitter,
        // then verifier): whatever frame comes out never passes the check.
        let mut b = s.bytes.clone();
        let n = b.len();
        b[at % n] ^= x;
        let mut v = Verifier::new(Some(k.clone()), Policy::Require, None);
        let mut r = ReplayTable::default();
        for m in FrameSplitter::default().push_datagram(&b) {
            prop_assert!(!k.verifies(&m), "a changed frame verified");
            prop_assert!(v.check(&m, ts, &mut r).is_err());
        }
    }

    #[test]
    fn ssc32_command_lines_never_panic_the_parser(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let _ = aeromanip::ssc32::parse_command(&bytes);
    }

    #[test]
    fn mutated_configurations_are_refused_or_valid_never_a_panic(
        edits in proptest::collection::vec((any::<usize>(), prop_oneof![
            Just("nan"), Just("inf"), Just("-1e308"), Just("1e308"), Just("0"), Just("-"),
            Just("\""), Just("["), Just("]"), Just("="), Just("\n"), Just("x"), Just("1e-300"),
        ]), 1..4),
    ) {
        let mut text = aeromanip::config::EMBEDDED_PELICAN.to_string();
        for (at, with) in &edits {
            let mut i = at % text.len();
            while !text.is_char_boundary(i) {
                i -= 1;
            }
            text.insert_str(i, with);
        }
        if let Ok(c) = Config::from_toml_str(&text, "fuzz.toml") {
            // Accepted: then it checks clean again.
            prop_assert!(c.check_daemon_keys().is_empty());
        }
    }

    #[test]
    fn mutated_trajectories_are_refused_or_valid_never_a_panic(
        at in any::<usize>(),
        with in prop_oneof![Just("nan"), Just("1e300"), Just("-"), Just("0"), Just("\""), Just("\n[x]\n")],
    ) {
        let mut text = include_str!("../config/trajectories/helix_fixed.toml").to_string();
        let mut i = at % text.len();
        while !text.is_char_boundary(i) {
            i -= 1;
        }
        text.insert_str(i, with);
        if let Ok(t) = aeromanip::trajectory::file::parse_trajectory(&text, "fuzz.toml") {
            prop_assert!(t.duration().is_finite() && t.duration() > 0.0);
        }
    }

    #[test]
    fn random_parameter_files_are_refused_or_in_range(
        body in "(([A-Z_]{1,12}|ZETA_KP_X|FS_ACTION|GCS_LOSS_T) [-0-9.eE+naif]{1,12}\n){0,6}",
        good_crc in any::<bool>(),
    ) {
        // With its checksum right half the time, so the lines themselves are parsed.
        let text = if good_crc {
            format!("{body}# crc32 {:08x}\n", aeromanip::params::crc32(body.as_bytes()))
        } else {
            body.clone()
        };
        let table = aeromanip::params::ParamTable::new(3);
        if let Ok(values) = aeromanip::params::parse_file(&text, &table) {
            for (k, v) in values {
                prop_assert!(table.find(&k).is_some() && v.is_finite(), "{k} {v}");
            }
        }
    }
}

#[test]
fn a_heartbeat_encodes_to_a_frame_the_intake_takes() {
    // The harness's own sanity: a good frame passes `well_formed`.
    let f = encode_frame(
        MavHeader::default(),
        &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
    );
    assert_eq!(FrameSplitter::default().push_datagram(&f.bytes), vec![f]);
}
