//! A deterministic mutation engine: input `i` of a run with seed `s` is always the same bytes
//! (a seed input picked and mutated by a splitmix64 stream of `(s, i)`), so any finding can be
//! regenerated from its iteration number as well as from the saved file.

/// splitmix64: small, fast and good enough to pick mutations.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64, iter: u64) -> Self {
        let mut r = Rng(seed ^ iter.wrapping_mul(0xA24B_AED4_963E_E407));
        r.next();
        r
    }
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    pub fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }
}

/// Integers that break size arithmetic, as 64-bit patterns.
const INTERESTING: &[u64] = &[
    0,
    1,
    2,
    3,
    4,
    7,
    8,
    16,
    0x7f,
    0x80,
    0xff,
    0x100,
    0x7fff,
    0x8000,
    0xffff,
    0x1_0000,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
    0x1_0000_0000,
    0x7fff_ffff_ffff_ffff,
    0x8000_0000_0000_0000,
    u64::MAX,
    u64::MAX - 1,
];

/// Decimal texts for numeric fields of text formats.
const NUMBERS: &[&str] = &[
    "0",
    "1",
    "-1",
    "2",
    "3",
    "65535",
    "16777216",
    "16777217",
    "2147483647",
    "4294967295",
    "4294967296",
    "9223372036854775807",
    "18446744073709551615",
    "18446744073709551616",
    "99999999999999999999999",
    "1e309",
    "-1e309",
    "nan",
    "inf",
    "0x7fffffff",
    "1.5",
    "-0",
];

/// What a target contributes to mutation: its seed inputs, tokens worth inserting, and the
/// largest input to produce.
pub struct Corpus<'a> {
    pub seeds: &'a [Vec<u8>],
    pub tokens: &'a [&'a [u8]],
    pub max_len: usize,
}

/// Input number `iter` of the run with `seed`.
pub fn generate(corpus: &Corpus, seed: u64, iter: u64, out: &mut Vec<u8>) {
    let mut rng = Rng::new(seed, iter);
    out.clear();
    if let Some(s) = corpus.seeds.get(rng.below(corpus.seeds.len())) {
        out.extend_from_slice(s);
    }
    // mostly a few mutations (inputs close to valid go deep), sometimes many
    let rounds = if rng.chance(8) { 1 + rng.below(64) } else { 1 + rng.below(6) };
    for _ in 0..rounds {
        mutate_once(corpus, &mut rng, out);
        out.truncate(corpus.max_len);
    }
}

fn range(rng: &mut Rng, len: usize, max: usize) -> (usize, usize) {
    let start = rng.below(len + 1);
    let n = 1 + rng.below(max);
    (start, (start + n).min(len))
}

fn mutate_once(corpus: &Corpus, rng: &mut Rng, buf: &mut Vec<u8>) {
    let len = buf.len();
    match rng.below(11) {
        0 if len > 0 => {
            let i = rng.below(len);
            buf[i] ^= 1 << rng.below(8);
        }
        1 if len > 0 => {
            let i = rng.below(len);
            buf[i] = rng.next() as u8;
        }
        2 => {
            let at = rng.below(len + 1);
            let n = 1 + rng.below(16);
            let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
            buf.splice(at..at, bytes);
        }
        3 if len > 0 => {
            let (a, b) = range(rng, len, 64);
            buf.drain(a..b);
        }
        4 if len > 0 => {
            // duplicate a range somewhere (nesting, repeated fields)
            let (a, b) = range(rng, len, 256);
            let chunk = buf[a..b].to_vec();
            let at = rng.below(len + 1);
            let times = if rng.chance(16) { 1 + rng.below(200) } else { 1 };
            for _ in 0..times {
                buf.splice(at..at, chunk.iter().copied());
            }
        }
        5 if len > 0 => {
            // an interesting integer, 1, 2, 4 or 8 bytes, little- or big-endian
            let v = INTERESTING[rng.below(INTERESTING.len())];
            let width = 1 << rng.below(4);
            let bytes = if rng.chance(4) { v.to_be_bytes() } else { v.to_le_bytes() };
            let src = if rng.chance(4) { &bytes[8 - width..] } else { &bytes[..width] };
            let at = rng.below(len);
            for (k, &b) in src.iter().enumerate() {
                if let Some(slot) = buf.get_mut(at + k) {
                    *slot = b;
                }
            }
        }
        6 if len > 0 => {
            // splice a piece of another seed in
            let Some(other) = corpus.seeds.get(rng.below(corpus.seeds.len())) else { return };
            if other.is_empty() {
                return;
            }
            let (a, b) = range(rng, other.len(), 512);
            let at = rng.below(len + 1);
            buf.splice(at..at, other[a..b].iter().copied());
        }
        7 if !corpus.tokens.is_empty() => {
            let t = corpus.tokens[rng.below(corpus.tokens.len())];
            let at = rng.below(len + 1);
            buf.splice(at..at, t.iter().copied());
        }
        8 => replace_number(rng, buf),
        9 if len > 1 => {
            // a varint-style length byte pushed high (protobuf and length-prefixed formats)
            let i = rng.below(len);
            buf[i] |= 0x80;
        }
        _ if len > 0 => {
            let (a, b) = range(rng, len, 8);
            let byte = rng.next() as u8;
            buf[a..b].fill(byte);
        }
        _ => buf.push(rng.next() as u8),
    }
}

/// Replaces one run of ASCII digits with a number from [`NUMBERS`] (or inserts one).
fn replace_number(rng: &mut Rng, buf: &mut Vec<u8>) {
    let n = NUMBERS[rng.below(NUMBERS.len())].as_bytes();
    let len = buf.len();
    let start = rng.below(len + 1);
    let Some(d) = buf.get(start..).and_then(|t| t.iter().position(u8::is_ascii_digit)) else {
        buf.splice(start..start, n.iter().copied());
        return;
    };
    let a = start + d;
    let b = buf[a..].iter().position(|c| !c.is_ascii_digit()).map_or(len, |e| a + e);
    buf.splice(a..b, n.iter().copied());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generation_is_deterministic_and_varied() {
        let seeds = vec![b"layer { name: \"a\" num_output: 10 }".to_vec()];
        let corpus = Corpus { seeds: &seeds, tokens: &[b"{"], max_len: 1 << 16 };
        let (mut a, mut b) = (Vec::new(), Vec::new());
        generate(&corpus, 5, 42, &mut a);
        generate(&corpus, 5, 42, &mut b);
        assert_eq!(a, b);
        let distinct: std::collections::BTreeSet<Vec<u8>> = (0..200)
            .map(|i| {
                let mut v = Vec::new();
                generate(&corpus, 5, i, &mut v);
                v
            })
            .collect();
        assert!(distinct.len() > 150, "{} distinct of 200", distinct.len());
    }
}
