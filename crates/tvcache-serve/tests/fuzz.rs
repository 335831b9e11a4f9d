//! The decoder and the request reader on arbitrary bytes and on mutated valid messages: they
//! never panic, and a decoded message never holds more collection slots than the item limit.

use proptest::prelude::*;
use tvcache_serve::msgpack::{Limits, Writer, decode};
use tvcache_serve::request::{Expect, parse};

fn expect() -> Expect {
    Expect {
        image: (4, 4),
        cameras: 1,
        proprio: 4,
        max_prompt_bytes: 64,
    }
}

/// A valid observation for [`expect`], packed as openpi's `msgpack_numpy` packs one.
fn valid() -> Vec<u8> {
    let mut w = Writer::default();
    w.map(3).str("observation/image").map(4);
    w.bin(b"__ndarray__").bool(true);
    w.bin(b"data").bin(&[9; 48]);
    w.bin(b"dtype").str("|u1");
    w.bin(b"shape").array(3).uint(4).uint(4).uint(3);
    w.str("observation/state")
        .ndarray_f32(&[4], &[0.1, 0.2, 0.3, 0.4]);
    w.str("prompt").str("open the drawer");
    w.buf
}

/// Decodes and reads `bytes`; checks the allocation bound on whatever decodes.
fn exercise(bytes: &[u8]) {
    if let Ok(value) = decode(bytes, Limits::WIRE) {
        assert!(value.reserved_slots() <= Limits::WIRE.max_items);
        assert!(value.reserved_slots() <= bytes.len());
        let _ = parse(&value, &expect());
    }
}

#[derive(Debug, Clone)]
enum Mutation {
    Set(usize, u8),
    Truncate(usize),
    Insert(usize, u8),
    Remove(usize),
    /// Overwrite four bytes with a big-endian value (a length prefix that lies).
    Length(usize, u32),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Mutation::Set(i, b)),
        any::<usize>().prop_map(Mutation::Truncate),
        (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Mutation::Insert(i, b)),
        any::<usize>().prop_map(Mutation::Remove),
        (any::<usize>(), any::<u32>()).prop_map(|(i, n)| Mutation::Length(i, n)),
    ]
}

fn apply(bytes: &mut Vec<u8>, m: &Mutation) {
    let len = bytes.len().max(1);
    match *m {
        Mutation::Set(i, b) => {
            if let Some(x) = bytes.get_mut(i % len) {
                *x = b;
            }
        }
        Mutation::Truncate(i) => bytes.truncate(i % len),
        Mutation::Insert(i, b) => bytes.insert(i % (bytes.len() + 1), b),
        Mutation::Remove(i) => {
            if !bytes.is_empty() {
                bytes.remove(i % bytes.len());
            }
        }
        Mutation::Length(i, n) => {
            let at = i % len;
            for (k, b) in n.to_be_bytes().into_iter().enumerate() {
                if let Some(x) = bytes.get_mut(at + k) {
                    *x = b;
                }
            }
        }
    }
}

#[test]
fn the_valid_message_reads() {
    let bytes = valid();
    let value = decode(&bytes, Limits::WIRE).expect("valid msgpack");
    parse(&value, &expect()).expect("a valid observation");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 4096, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..4096)) {
        exercise(&bytes);
    }

    #[test]
    fn mutated_messages_never_panic(mutations in proptest::collection::vec(mutation(), 1..6)) {
        let mut bytes = valid();
        for m in &mutations {
            apply(&mut bytes, m);
        }
        exercise(&bytes);
    }
}
