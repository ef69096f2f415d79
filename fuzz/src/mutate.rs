//! Mutations of seed inputs, aimed at what the parsers read: byte edits, cuts, splices, and
//! length/offset/number fields replaced by boundary values (in binary little-endian words and
//! in JSON text alike).

use sgwam::tensor::Rng;

/// Values that break size arithmetic: zero, one, powers of two around type limits.
const INTERESTING: &[u64] = &[
    0,
    1,
    2,
    7,
    8,
    255,
    256,
    65535,
    65536,
    0x7FFF_FFFF,
    0x8000_0000,
    0xFFFF_FFFF,
    1 << 32,
    1 << 40,
    0x7FFF_FFFF_FFFF_FFFF,
    0xFFFF_FFFF_FFFF_FFFF,
];

/// Number literals for JSON text.
const NUMBERS: &[&str] = &[
    "0",
    "-1",
    "1",
    "1e308",
    "-1e308",
    "1e-320",
    "18446744073709551615",
    "18446744073709551616",
    "4294967296",
    "1.5",
    "NaN",
    "null",
    "[]",
    "{}",
    "\"x\"",
];

/// A mutant of one of `corpus`: 1 to 8 stacked mutations.
pub fn mutant(corpus: &[Vec<u8>], rng: &mut Rng) -> Vec<u8> {
    let mut d = corpus[rng.below(corpus.len())].clone();
    for _ in 0..1 + rng.below(8) {
        mutate_once(&mut d, corpus, rng);
    }
    d
}

fn mutate_once(d: &mut Vec<u8>, corpus: &[Vec<u8>], rng: &mut Rng) {
    if d.is_empty() {
        d.push(rng.below(256) as u8);
        return;
    }
    let n = d.len();
    match rng.below(11) {
        0 => {
            let i = rng.below(n);
            d[i] ^= 1 << rng.below(8);
        }
        1 => {
            let i = rng.below(n);
            d[i] = rng.below(256) as u8;
        }
        2 => {
            // a little-endian word replaced by a boundary value (lengths, offsets)
            let w = [1usize, 2, 4, 8][rng.below(4)];
            if n >= w {
                let i = rng.below(n - w + 1);
                let v = INTERESTING[rng.below(INTERESTING.len())].to_le_bytes();
                d[i..i + w].copy_from_slice(&v[..w]);
            }
        }
        3 => d.truncate(rng.below(n)),
        4 => {
            let (a, b) = span(n, rng);
            d.drain(a..b);
        }
        5 => {
            let (a, b) = span(n, rng);
            let chunk = d[a..b].to_vec();
            let at = rng.below(n);
            d.splice(at..at, chunk);
        }
        6 => {
            // splice with another seed
            let other = &corpus[rng.below(corpus.len())];
            if !other.is_empty() {
                let (a, b) = span(other.len(), rng);
                let at = rng.below(n);
                d.splice(at..at.max(at + rng.below(16)).min(n), other[a..b].iter().copied());
            }
        }
        7 | 8 => {
            // a number in text (JSON fields, npy headers) replaced by a boundary literal
            let starts: Vec<usize> = (0..n).filter(|&i| d[i].is_ascii_digit() && (i == 0 || !d[i - 1].is_ascii_digit())).collect();
            if !starts.is_empty() {
                let s = starts[rng.below(starts.len())];
                let e = (s..n).find(|&i| !d[i].is_ascii_digit() && d[i] != b'.').unwrap_or(n);
                let lit = NUMBERS[rng.below(NUMBERS.len())];
                d.splice(s..e, lit.bytes());
            }
        }
        9 => {
            let at = rng.below(n + 1);
            let k = 1 + rng.below(32);
            let bytes: Vec<u8> = (0..k).map(|_| rng.below(256) as u8).collect();
            d.splice(at..at, bytes);
        }
        _ => {
            // a run of one byte (decompressors, repeated markers)
            let (a, b) = span(n, rng);
            let v = [0u8, 0xFF, b'0', b'[', b'{'][rng.below(5)];
            d[a..b].fill(v);
        }
    }
}

/// A random sub-range of at most 256 bytes of a buffer of length `n` > 0.
fn span(n: usize, rng: &mut Rng) -> (usize, usize) {
    let a = rng.below(n);
    let b = (a + 1 + rng.below(256)).min(n);
    (a, b)
}
