//! The spec digest that binds measurements and readiness to one spec.

/// FNV-1a (64 bit) of an encoded `EpisodeSpec`: the digest that `Measurement.spec_digest` and
/// `ControllerStatus.spec_digest` carry. It tells apart specs, it does not authenticate them
/// (anyone can compute it); authentication is the transport's job (TLS, access control).
pub fn spec_digest(spec_bytes: &[u8]) -> u64 {
    physics::hash::fnv1a(spec_bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_matches_its_published_test_vectors() {
        // From the FNV reference test suite (Fowler, Noll, Vo).
        assert_eq!(spec_digest(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(spec_digest(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(spec_digest(b"foobar"), 0x8594_4171_f739_67e8);
    }
}
