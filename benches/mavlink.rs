//! The per-frame work of the router: split a datagram into frames, decode,
//! check a signature, sign, one route lookup, and the renumbering per peer. The FCU link carries
//! ~4 frames per control tick in lockstep, so these bound its cost.
//!
//! Run: `cargo bench --bench mavlink`. Figures go in docs/performance.md.

use aeromanip::mav::dialect::*;
use aeromanip::mav::frame::{encode_frame, FrameSplitter};
use aeromanip::mav::routing::RouteTable;
use aeromanip::mav::sequencer::Sequencer;
use aeromanip::mav::signing::{Policy, ReplayTable, SigningKey, Verifier};
use aeromanip::mav::{MavHeader, MavMessage};
use criterion::{black_box, criterion_group, criterion_main, Criterion};

fn frames(c: &mut Criterion) {
    let imu = MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
        time_usec: 123_456_789,
        xacc: 0.1,
        yacc: -0.2,
        zacc: -9.81,
        xgyro: 0.01,
        ygyro: 0.02,
        zgyro: -0.03,
        ..Default::default()
    });
    let h = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 7,
    };
    let f = encode_frame(h, &imu);
    let mut split = FrameSplitter::default();
    c.bench_function("split_datagram_highres_imu", |b| {
        b.iter(|| split.push_datagram(black_box(&f.bytes)))
    });
    c.bench_function("decode_highres_imu", |b| b.iter(|| black_box(&f).decode()));
    let key = SigningKey::from_passphrase("bench");
    let mut ts = 1_000_000u64;
    c.bench_function("sign_frame", |b| {
        b.iter(|| {
            ts += 1;
            key.sign(black_box(&f), 1, ts)
        })
    });
    let mut v = Verifier::new(Some(key.clone()), Policy::Require, None);
    let mut replay = ReplayTable::default();
    let mut ts2 = 2_000_000u64;
    let signed: Vec<_> = (0..1024)
        .map(|_| {
            ts2 += 1;
            key.sign(&f, 1, ts2)
        })
        .collect();
    let mut i = 0;
    c.bench_function("verify_signed_frame", |b| {
        b.iter(|| {
            i = (i + 1) % signed.len();
            // Past the first lap every frame is a replay: still the full check.
            let _ = v.check(black_box(&signed[i]), 2_000_000, &mut replay);
        })
    });
    let mut t = RouteTable::default();
    for s in 0..20u8 {
        t.learn(s, 190, usize::from(s % 4));
    }
    let ports = [0usize, 1, 2, 3];
    c.bench_function("route_addressed", |b| {
        b.iter(|| t.destinations(Some(0), black_box(Some((7, 190))), &ports))
    });
    // Per frame sent to a peer: its number in that peer's sequence, and the
    // frame with it (CRC redone).
    let mut seq = Sequencer::<usize>::default();
    let mut n = 0u8;
    c.bench_function("renumber_for_a_peer", |b| {
        b.iter(|| {
            n = n.wrapping_add(1);
            seq.arrived((1, 1), n);
            let s = seq.next(black_box(3), (1, 1), n);
            f.with_sequence(s)
        })
    });
}

criterion_group!(benches, frames);
criterion_main!(benches);
