//! Content digests (XXH3-128, the `xxhash-rust` crate) of files and tensors: what keys a trained
//! model, a cache or a checkpoint to the exact bytes it was made from. XXH3 runs at memory speed,
//! so a data root of tens of GB or a training set of a GB is digested in the time it takes to read.

use std::io::Read;
use std::path::Path;
use tch::{Kind, Tensor};
use xxhash_rust::xxh3::Xxh3;

/// A file's length and digest, streamed in 1 MiB reads; `None` when the file does not exist.
pub fn file_digest(path: &Path) -> std::io::Result<Option<(u64, u128)>> {
    let mut file = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e),
    };
    let mut hasher = Xxh3::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut len = 0u64;
    loop {
        match file.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                hasher.update(&buf[..n]);
                len += n as u64;
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        }
    }
    Ok(Some((len, hasher.digest128())))
}

/// The digest of a tensor's shape and float32 values (converted when stored otherwise), read in
/// chunks of the first dimension so that a large training set is not copied whole.
pub fn tensor_digest(t: &Tensor) -> u128 {
    let mut hasher = Xxh3::new();
    for d in t.size() {
        hasher.update(&d.to_le_bytes());
    }
    let t = t.to_kind(Kind::Float).contiguous();
    let rows = t.size().first().copied().unwrap_or(1).max(1);
    let per_chunk = (rows / 64).max(1);
    let flat = if t.dim() == 0 { t.reshape([1]) } else { t };
    let mut at = 0;
    while at < rows && flat.numel() > 0 {
        let n = per_chunk.min(rows - at);
        let chunk = Vec::<f32>::try_from(flat.narrow(0, at, n).flatten(0, -1))
            .expect("a float tensor converts to Vec<f32>");
        let bytes: Vec<u8> = chunk.iter().flat_map(|v| v.to_le_bytes()).collect();
        hasher.update(&bytes);
        at += n;
    }
    hasher.digest128()
}

/// A digest as 32 hex digits.
pub fn hex(digest: u128) -> String {
    format!("{digest:032x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_digest_sees_a_same_size_edit_and_absence() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f.csv");
        assert_eq!(file_digest(&p).unwrap(), None);
        std::fs::write(&p, "a,1.000\n").unwrap();
        let a = file_digest(&p).unwrap().unwrap();
        std::fs::write(&p, "a,1.001\n").unwrap();
        let b = file_digest(&p).unwrap().unwrap();
        assert_eq!(a.0, b.0);
        assert_ne!(a.1, b.1);
        assert_eq!(a.1, xxhash_rust::xxh3::xxh3_128(b"a,1.000\n"));
    }

    #[test]
    fn a_tensor_digest_sees_values_and_shape_not_chunking() {
        let t = Tensor::arange(600, (Kind::Float, tch::Device::Cpu)).reshape([200, 3]);
        let same = Tensor::arange(600, (Kind::Float, tch::Device::Cpu)).reshape([200, 3]);
        assert_eq!(tensor_digest(&t), tensor_digest(&same));
        assert_ne!(tensor_digest(&t), tensor_digest(&t.reshape([3, 200])));
        let edited = t.copy();
        let _ = edited.get(199).get(2).fill_(-1.0);
        assert_ne!(tensor_digest(&t), tensor_digest(&edited));
        // the chunked read equals one pass over the values
        let mut h = Xxh3::new();
        h.update(&200i64.to_le_bytes());
        h.update(&3i64.to_le_bytes());
        for v in Vec::<f32>::try_from(t.flatten(0, -1)).unwrap() {
            h.update(&v.to_le_bytes());
        }
        assert_eq!(tensor_digest(&t), h.digest128());
    }
}
