//! Mutation fuzzing with proptest: a valid input from a seed set, then a few byte edits biased towards the
//! syntax of our text formats (JSON, CSV, XML, SSE), so that mutants stay near-valid and reach deep into the
//! decoders. The workspace's `*_never_panic` tests draw their mutants from here (beside random bytes and
//! text); proptest shrinks what fails and keeps it in the crate's `proptest-regressions/`. The case count
//! is proptest's (`PROPTEST_CASES`, 256 by default): CI runs that, a long run sets it higher.

use proptest::prelude::*;

/// One byte edit; positions wrap around the input's length.
#[derive(Debug, Clone)]
pub enum Mutation {
    Flip(usize, u8),
    Insert(usize, u8),
    Delete(usize),
    Truncate(usize),
    /// Copies `len` bytes from the first position to the second.
    Splice(usize, usize, usize),
}

/// Bytes that matter to our formats' syntax, drawn as often as any other byte.
const SYNTAX: &[u8] = b"{}[]\",:0123456789.-+eE ntfu\\<>/=\n\r#";

pub fn arb_mutation() -> impl Strategy<Value = Mutation> {
    let byte = prop_oneof![any::<u8>(), prop::sample::select(SYNTAX.to_vec())];
    prop_oneof![
        (any::<usize>(), 0..8_u8).prop_map(|(i, b)| Mutation::Flip(i, 1 << b)),
        (any::<usize>(), byte).prop_map(|(i, b)| Mutation::Insert(i, b)),
        any::<usize>().prop_map(Mutation::Delete),
        any::<usize>().prop_map(Mutation::Truncate),
        (any::<usize>(), any::<usize>(), 1..64_usize).prop_map(|(from, to, len)| Mutation::Splice(from, to, len)),
    ]
}

pub fn apply(bytes: &mut Vec<u8>, m: &Mutation) {
    let len = bytes.len();
    match *m {
        Mutation::Flip(i, mask) if len > 0 => bytes[i % len] ^= mask,
        Mutation::Insert(i, b) => bytes.insert(i % (len + 1), b),
        Mutation::Delete(i) if len > 0 => {
            bytes.remove(i % len);
        }
        Mutation::Truncate(i) => bytes.truncate(i % (len + 1)),
        Mutation::Splice(from, to, n) if len > 0 => {
            let from = from % len;
            let chunk = bytes[from..(from + n).min(len)].to_vec();
            let to = to % (len + 1);
            bytes.splice(to..to, chunk);
        }
        _ => {}
    }
}

/// One of `seeds` after one to eight mutations.
pub fn mutated(seeds: Vec<Vec<u8>>) -> impl Strategy<Value = Vec<u8>> {
    (prop::sample::select(seeds), prop::collection::vec(arb_mutation(), 1..8)).prop_map(|(mut bytes, edits)| {
        for m in &edits {
            apply(&mut bytes, m);
        }
        bytes
    })
}

/// [`mutated`] as text (invalid UTF-8 replaced), for decoders that take `&str`.
pub fn mutated_text(seeds: &[&str]) -> impl Strategy<Value = String> {
    mutated(seeds.iter().map(|s| s.as_bytes().to_vec()).collect())
        .prop_map(|bytes| String::from_utf8_lossy(&bytes).into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_splice_copies_within_the_input() {
        let mut bytes = b"abcdef".to_vec();
        apply(&mut bytes, &Mutation::Splice(1, 6, 2));
        assert_eq!(bytes, b"abcdefbc");
        apply(&mut bytes, &Mutation::Truncate(3));
        assert_eq!(bytes, b"abc");
        let mut empty = Vec::new();
        for m in [Mutation::Flip(3, 1), Mutation::Delete(0), Mutation::Splice(0, 0, 4)] {
            apply(&mut empty, &m);
        }
        assert!(empty.is_empty());
    }
}
