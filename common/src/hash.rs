//! FNV-1a (64 bit, the `fnv` crate): a hash that is stable across machines and Rust versions
//! (unlike `std::hash`'s default), behind seeds derived from names, per-key randomness and
//! content fingerprints.

use fnv::FnvHasher;
use std::hash::Hasher;

/// FNV-1a's offset basis: a state that mixes a seed into it starts from `OFFSET_BASIS ^ seed`.
pub const OFFSET_BASIS: u64 = 0xcbf29ce484222325;

/// An FNV-1a state fed by chained writes.
#[derive(Default)]
pub struct Fnv1a(FnvHasher);

impl Fnv1a {
    /// A state that starts from another basis.
    pub fn with_basis(basis: u64) -> Self {
        Fnv1a(FnvHasher::with_key(basis))
    }

    pub fn write(mut self, bytes: impl AsRef<[u8]>) -> Self {
        self.0.write(bytes.as_ref());
        self
    }

    pub fn finish(self) -> u64 {
        self.0.finish()
    }
}

/// FNV-1a of one byte string.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    Fnv1a::default().write(bytes).finish()
}

/// FNV-1a of several byte strings, each followed by the byte 0xff so that `["ab", "c"]` and
/// `["a", "bc"]` differ (0xff never occurs in UTF-8).
pub fn fnv1a_parts(parts: &[&[u8]]) -> u64 {
    parts
        .iter()
        .fold(Fnv1a::default(), |h, p| h.write(p).write([0xff]))
        .finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_published_test_vectors() {
        // the FNV reference's vectors (draft-eastlake-fnv, FNV-1a 64)
        assert_eq!(fnv1a(b""), 0xcbf29ce484222325);
        assert_eq!(fnv1a(b"a"), 0xaf63dc4c8601ec8c);
        assert_eq!(fnv1a(b"foobar"), 0x85944171f73967e8);
    }

    #[test]
    fn parts_are_separated() {
        assert_ne!(fnv1a_parts(&[b"ab", b"c"]), fnv1a_parts(&[b"a", b"bc"]));
        assert_eq!(fnv1a_parts(&[b"ab"]), fnv1a(b"ab\xff"));
    }
}
