//! Identities recorded with every episode: which policy package and which memory were
//! deployed, as content hashes, so that a recording names exactly what produced it.

use crate::record::Identity;
use std::io::Read;
use std::path::Path;
use xxhash_rust::xxh3::Xxh3;

fn hash_file(h: &mut Xxh3, path: &Path, limit: Option<u64>) -> std::io::Result<()> {
    let f = fileio::open_input(path)?;
    let mut r: Box<dyn Read> = match limit {
        Some(n) => Box::new(f.take(n)),
        None => Box::new(f),
    };
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = r.read(&mut buf)?;
        if n == 0 {
            return Ok(());
        }
        h.update(&buf[..n]);
    }
}

/// A whole file's contents: hex xxh3-128 (the identity of a recording whose re-encoded
/// trajectory is cached, [`crate::recording::encode::encode_cached`]).
pub fn file_digest(path: &Path) -> std::io::Result<String> {
    let mut h = Xxh3::new();
    hash_file(&mut h, path, None)?;
    Ok(format!("{:032x}", h.digest128()))
}

/// A memory file: its 4 KiB header, which holds the checksums of every section.
pub fn memory(path: &Path) -> std::io::Result<Identity> {
    let mut h = Xxh3::new();
    hash_file(&mut h, path, Some(4096))?;
    Ok(Identity {
        path: path.display().to_string(),
        hash: format!("{:016x}", h.digest()),
    })
}

/// A policy package directory: every file in it (names and contents, in name order).
pub fn package(dir: &Path) -> std::io::Result<Identity> {
    let mut files: Vec<_> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    let mut h = Xxh3::new();
    for f in &files {
        h.update(
            f.file_name()
                .map(|n| n.as_encoded_bytes())
                .unwrap_or_default(),
        );
        hash_file(&mut h, f, None)?;
    }
    Ok(Identity {
        path: dir.display().to_string(),
        hash: format!("{:016x}", h.digest()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identities_change_with_content_only() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("policy.toml"), "a").unwrap();
        std::fs::write(d.path().join("net.onnx"), "b").unwrap();
        let a = package(d.path()).unwrap();
        assert_eq!(a, package(d.path()).unwrap());
        std::fs::write(d.path().join("net.onnx"), "c").unwrap();
        assert_ne!(a.hash, package(d.path()).unwrap().hash);
        let mut expected = Xxh3::new();
        for (n, c) in [("net.onnx", "c"), ("policy.toml", "a")] {
            expected.update(n.as_bytes());
            expected.update(c.as_bytes());
        }
        assert_eq!(
            package(d.path()).unwrap().hash,
            format!("{:016x}", expected.digest())
        );
    }
}
