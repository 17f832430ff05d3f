//! The byte mutations applied to seed inputs: AFL's "havoc" stage (bit flips, interesting
//! values, arithmetic, block deletion, duplication and insertion, random bytes, splicing with
//! another seed, truncation) plus two text-aware ones for the JSON and TOML parts of the
//! formats (a dictionary token, and replacing a number with an extreme one), stacked 1 to 64
//! deep. Written here rather than taken from LibAFL: its mutators only work inside its own
//! state, corpus and executor machinery, which is a far larger build than these ~200 lines.
//!
//! The mutations depend only on the generator's seed and the corpus, never on what an
//! execution did (no coverage feedback), so a run's sequence of inputs can be replayed exactly
//! (the supervisor relies on that to recover the input that aborted a child).

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Bytes worth trying at any position.
const INTERESTING_8: [u8; 10] = [0, 1, 0x7f, 0x80, 0xff, 16, 32, 64, 100, b'9'];
/// Values worth writing as 2, 4 or 8 little- or big-endian bytes (lengths, counts, offsets).
const INTERESTING_64: [u64; 12] = [
    0,
    1,
    0x7f,
    0xff,
    0xffff,
    0x7fff_ffff,
    0xffff_ffff,
    0x1_0000_0000,
    1_000_000_000_000,
    0x7fff_ffff_ffff_ffff,
    u64::MAX,
    u64::MAX - 7,
];
/// Numbers worth writing where the text has one: zero, negative, the edges of u32, u64 and
/// i64, a length of 10^12 elements, floats out of every range, and non-numbers.
const EXTREME_NUMBERS: [&str; 16] = [
    "0",
    "-1",
    "1",
    "4294967295",
    "4294967296",
    "9223372036854775807",
    "18446744073709551615",
    "18446744073709551616",
    "1000000000000",
    "1e12",
    "1e308",
    "-1e308",
    "1e-320",
    "0.0001",
    "nan",
    "inf",
];

/// Generates mutated inputs from a corpus of seeds.
pub struct Mutator {
    rng: ChaCha8Rng,
    /// Tokens of the target's format that the dictionary mutation inserts.
    dictionary: &'static [&'static str],
    /// Inputs are cut to this many bytes.
    max_len: usize,
}

impl Mutator {
    /// A mutator drawing from `rng`.
    pub fn new(rng: ChaCha8Rng, dictionary: &'static [&'static str], max_len: usize) -> Self {
        Self {
            rng,
            dictionary,
            max_len,
        }
    }

    /// The next input: a seed of `corpus` mutated by a stack of 1 to 64 havoc operations.
    pub fn next_input(&mut self, corpus: &[Vec<u8>]) -> Vec<u8> {
        let mut input = corpus[self.rng.random_range(0..corpus.len())].clone();
        let depth = 1usize << self.rng.random_range(0..7);
        for _ in 0..depth {
            self.mutate_once(&mut input, corpus);
        }
        input.truncate(self.max_len);
        input
    }

    /// True with probability `p`, from the same generator (so a run stays replayable).
    pub fn chance(&mut self, p: f64) -> bool {
        self.rng.random_bool(p)
    }

    fn pos(&mut self, len: usize) -> usize {
        if len == 0 {
            0
        } else {
            self.rng.random_range(0..len)
        }
    }

    /// A block length, mostly small (AFL's choice: short blocks most of the time).
    fn block_len(&mut self, limit: usize) -> usize {
        if limit == 0 {
            return 0;
        }
        let cap = match self.rng.random_range(0..10) {
            0..=5 => 8,
            6..=8 => 128,
            _ => 4096,
        };
        self.rng.random_range(1..=cap.min(limit))
    }

    fn mutate_once(&mut self, input: &mut Vec<u8>, corpus: &[Vec<u8>]) {
        let len = input.len();
        match self.rng.random_range(0..14) {
            0 if len > 0 => {
                let p = self.pos(len);
                input[p] ^= 1 << self.rng.random_range(0..8);
            }
            1 if len > 0 => {
                let p = self.pos(len);
                input[p] = INTERESTING_8[self.rng.random_range(0..INTERESTING_8.len())];
            }
            2 if len >= 2 => {
                let width = [2usize, 4, 8][self.rng.random_range(0..3)].min(len);
                let v = INTERESTING_64[self.rng.random_range(0..INTERESTING_64.len())];
                let bytes = if self.rng.random_bool(0.5) {
                    v.to_le_bytes()
                } else {
                    v.to_be_bytes()
                };
                let p = self.pos(len - width + 1);
                input[p..p + width].copy_from_slice(&bytes[..width]);
            }
            3 if len > 0 => {
                let p = self.pos(len);
                let delta = self.rng.random_range(1..=35u8);
                input[p] = if self.rng.random_bool(0.5) {
                    input[p].wrapping_add(delta)
                } else {
                    input[p].wrapping_sub(delta)
                };
            }
            4 if len > 0 => {
                let p = self.pos(len);
                input[p] = self.rng.random();
            }
            5 if len > 1 => {
                let n = self.block_len(len - 1);
                let p = self.pos(len - n + 1);
                input.drain(p..p + n);
            }
            6 if len > 0 => {
                let n = self.block_len(len);
                let from = self.pos(len - n + 1);
                let block = input[from..from + n].to_vec();
                let at = self.pos(len + 1);
                input.splice(at..at, block);
            }
            7 => {
                let n = self.block_len(64);
                let byte = if self.rng.random_bool(0.5) {
                    self.rng.random()
                } else {
                    input.get(self.pos(len)).copied().unwrap_or(0)
                };
                let at = self.pos(len + 1);
                input.splice(at..at, std::iter::repeat_n(byte, n));
            }
            8 => {
                let other = &corpus[self.rng.random_range(0..corpus.len())];
                if !other.is_empty() && len > 0 {
                    let n = self.block_len(other.len().min(len));
                    let from = self.pos(other.len() - n + 1);
                    let at = self.pos(len - n + 1);
                    input[at..at + n].copy_from_slice(&other[from..from + n]);
                }
            }
            9 => {
                let other = &corpus[self.rng.random_range(0..corpus.len())];
                let cut = self.pos(len + 1);
                let from = self.pos(other.len() + 1);
                input.truncate(cut);
                input.extend_from_slice(&other[from..]);
            }
            10 if len > 0 => {
                let cut = self.pos(len);
                input.truncate(cut);
            }
            11 if !self.dictionary.is_empty() => {
                let token = self.dictionary[self.rng.random_range(0..self.dictionary.len())];
                let at = self.pos(len + 1);
                if self.rng.random_bool(0.5) {
                    input.splice(at..at, token.bytes());
                } else {
                    let end = (at + token.len()).min(len);
                    input.splice(at..end, token.bytes());
                }
            }
            12 => self.replace_number(input),
            _ => {
                let p = self.pos(len + 1);
                let n = self.block_len(16);
                let bytes: Vec<u8> = (0..n).map(|_| self.rng.random()).collect();
                input.splice(p..p, bytes);
            }
        }
    }

    /// Replaces the run of digits around a random position with an extreme number (a no-op
    /// when the input has no digit after that position).
    fn replace_number(&mut self, input: &mut Vec<u8>) {
        let start = self.pos(input.len());
        let Some(offset) = input[start..].iter().position(u8::is_ascii_digit) else {
            return;
        };
        let in_number = |b: u8| b.is_ascii_digit() || b".eE+-".contains(&b);
        let mut begin = start + offset;
        while begin > 0 && in_number(input[begin - 1]) {
            begin -= 1;
        }
        let mut end = start + offset;
        while end < input.len() && in_number(input[end]) {
            end += 1;
        }
        let number = EXTREME_NUMBERS[self.rng.random_range(0..EXTREME_NUMBERS.len())];
        input.splice(begin..end, number.bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn mutator(seed: u64) -> Mutator {
        Mutator::new(ChaCha8Rng::seed_from_u64(seed), &["token"], 256)
    }

    #[test]
    fn the_same_seed_gives_the_same_inputs_and_lengths_stay_capped() {
        let corpus = vec![
            b"name = \"x\"\nseed = 12\n".to_vec(),
            vec![0u8; 300],
            vec![],
        ];
        let (mut a, mut b) = (mutator(7), mutator(7));
        let mut changed = 0;
        for _ in 0..2000 {
            let (x, y) = (a.next_input(&corpus), b.next_input(&corpus));
            assert_eq!(x, y);
            assert!(x.len() <= 256);
            changed += usize::from(!corpus.contains(&x));
        }
        assert!(
            changed > 1500,
            "only {changed} of 2000 inputs differ from every seed"
        );
        assert_ne!(
            mutator(8).next_input(&corpus),
            mutator(7).next_input(&corpus)
        );
    }

    #[test]
    fn numbers_are_replaced_whole() {
        let mut m = mutator(1);
        for _ in 0..50 {
            let mut input = b"a = 123.5e3\n".to_vec();
            m.replace_number(&mut input);
            let text = String::from_utf8(input).unwrap();
            let value = text.trim_start_matches("a = ").trim_end();
            // Unchanged when the position drawn is past the number.
            assert!(
                value == "123.5e3" || EXTREME_NUMBERS.contains(&value),
                "{text:?}"
            );
        }
    }
}
