//! `aeromanip keygen`: a MAVLink 2 signing key for the daemon and its
//! ground stations. The key is SHA-256 of a passphrase, as MAVProxy and
//! QGC's single-key builds derive it, so the passphrase is what a ground
//! station is given; the file holds the key as 64 hex digits, mode 0600.

use aeromanip::mav::signing::SigningKey;
use anyhow::{bail, Context, Result};
use std::io::{Read, Write};
use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
use std::path::Path;
use std::process::ExitCode;

/// 32 symbols: 5 bits a character, none to mistake for another.
const ALPHABET: &[u8; 32] = b"abcdefghijkmnpqrstuvwxyz23456789";

/// 24 random characters (120 bits) in four groups.
fn random_passphrase() -> Result<String> {
    let mut bytes = [0u8; 24];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .context("/dev/urandom: cannot read random bytes")?;
    let chars: Vec<char> = bytes
        .iter()
        .map(|b| ALPHABET[usize::from(b & 31)] as char)
        .collect();
    Ok(chars
        .chunks(6)
        .map(|c| c.iter().collect::<String>())
        .collect::<Vec<_>>()
        .join("-"))
}

fn hex(k: &SigningKey) -> String {
    k.0.iter().map(|b| format!("{b:02x}")).collect()
}

pub fn keygen(out: &Path, passphrase: Option<&str>, force: bool) -> Result<ExitCode> {
    let phrase = match passphrase {
        Some(p) if p.chars().count() < 12 => {
            bail!(
                "--passphrase: {} characters is too short to sign with (at least 12)",
                p.chars().count()
            )
        }
        Some(p) => p.to_string(),
        None => random_passphrase()?,
    };
    let key = SigningKey::from_passphrase(&phrase);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .create_new(!force)
        .truncate(true)
        .mode(0o600)
        .open(out)
        .with_context(|| {
            format!(
                "{}: cannot create the key file{}",
                out.display(),
                if force {
                    ""
                } else {
                    " (it exists? --force replaces it)"
                }
            )
        })?;
    // An existing file replaced with --force keeps its mode otherwise.
    f.set_permissions(std::fs::Permissions::from_mode(0o600))
        .with_context(|| format!("{}: cannot make it private (0600)", out.display()))?;
    f.write_all(format!("{}\n", hex(&key)).as_bytes())
        .and_then(|_| f.sync_all())
        .with_context(|| format!("{}: cannot write the key", out.display()))?;
    let file = out.display();
    println!("wrote {file} (mode 0600): the signing key, SHA-256 of this passphrase:");
    println!();
    println!("    {phrase}");
    println!();
    println!("daemon:     [daemon.signing] key_file = \"{file}\"   (or --signing-key-file {file})");
    println!("MAVProxy:   signing key {phrase}");
    println!("QGC:        Application Settings > Telemetry > MAVLink 2 Signing: the passphrase (single-key builds) or the hex key of {file} (Raw Key)");
    println!("pymavlink:  conn.setup_signing(hashlib.sha256(b\"{phrase}\").digest(), sign_outgoing=True)");
    println!();
    println!("Anyone with the passphrase or the file commands the vehicle: keep both private.");
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passphrases_are_random_in_four_groups_of_the_alphabet() {
        let a = random_passphrase().unwrap();
        let b = random_passphrase().unwrap();
        assert_ne!(a, b);
        assert_eq!(a.len(), 27);
        assert_eq!(a.split('-').count(), 4);
        assert!(a.bytes().all(|c| c == b'-' || ALPHABET.contains(&c)), "{a}");
    }

    #[test]
    fn the_key_file_is_private_holds_the_passphrases_hash_and_is_not_overwritten() {
        let dir = std::env::temp_dir().join(format!("aeromanip-keygen-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("signing.key");
        let _ = std::fs::remove_file(&f);
        keygen(&f, Some("correct-horse-battery"), false).unwrap();
        let text = std::fs::read_to_string(&f).unwrap();
        assert_eq!(
            SigningKey::from_hex(&text).unwrap(),
            SigningKey::from_passphrase("correct-horse-battery")
        );
        let mode = std::fs::metadata(&f).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        let again = keygen(&f, Some("another-passphrase"), false).unwrap_err();
        assert!(again.to_string().contains("--force"), "{again:#}");
        assert_eq!(std::fs::read_to_string(&f).unwrap(), text, "kept");
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o644)).unwrap();
        keygen(&f, Some("another-passphrase"), true).unwrap();
        assert_ne!(std::fs::read_to_string(&f).unwrap(), text);
        assert_eq!(
            std::fs::metadata(&f).unwrap().permissions().mode() & 0o777,
            0o600
        );
        assert!(keygen(&f, Some("short"), true).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
