//! Most-significant-digit radix sort of records by a 64-bit key.
//!
//! Both fast neighbour searches start by sorting every point once by an
//! integer key (a Morton key in 2-D, the order-preserving bits of the
//! coordinate in 1-D). A comparison sort of 10^6 records costs several
//! times the whole search budget, so the sort is by bytes, from the top:
//! one histogram pass per byte, skipping bytes that every key in a bucket
//! shares (attractors fill a small part of their key space, so leading
//! bytes are often constant), and handing buckets small enough to sit in L1
//! to the standard library's sort. Records carry their payload (the point's
//! coordinates) through the sort: moving it with the key in streaming passes
//! is cheaper than one random gather afterwards. The order of equal keys is
//! unspecified.

/// A record sorted by [`sort_keyed`].
pub(super) trait Keyed: Copy {
    fn key(&self) -> u64;
}

impl Keyed for (u64, u32) {
    fn key(&self) -> u64 {
        self.0
    }
}

/// Buckets at most this long are finished with a comparison sort.
const SMALL: usize = 48;

/// Sorts `items` by key, ascending.
pub(super) fn sort_keyed<T: Keyed>(items: &mut [T]) {
    if items.len() <= SMALL {
        items.sort_unstable_by_key(T::key);
        return;
    }
    let first = items[0].key();
    let differing = items
        .iter()
        .fold(0u64, |acc, item| acc | (item.key() ^ first));
    if differing == 0 {
        return;
    }
    let top_bit = 63 - differing.leading_zeros();
    let mut scratch = items.to_vec();
    sort_in_place(items, &mut scratch, top_bit / 8 * 8);
}

/// Where the bytes of the keys at `shift` send each record.
struct Buckets {
    counts: [usize; 256],
    /// No two records differ in this byte.
    single: bool,
}

impl Buckets {
    fn count<T: Keyed>(items: &[T], shift: u32) -> Self {
        let mut counts = [0usize; 256];
        for item in items {
            counts[((item.key() >> shift) & 0xFF) as usize] += 1;
        }
        let single = counts.contains(&items.len());
        Self { counts, single }
    }

    /// Moves `from` into `to`, bucket by bucket, and returns the ranges.
    fn scatter<T: Keyed>(&self, from: &[T], to: &mut [T], shift: u32) -> [(usize, usize); 256] {
        let mut ranges = [(0, 0); 256];
        let mut next = [0usize; 256];
        let mut total = 0;
        for ((range, slot), &count) in ranges.iter_mut().zip(next.iter_mut()).zip(&self.counts) {
            *range = (total, total + count);
            *slot = total;
            total += count;
        }
        for &item in from {
            let bucket = ((item.key() >> shift) & 0xFF) as usize;
            to[next[bucket]] = item;
            next[bucket] += 1;
        }
        ranges
    }
}

/// Sorts `items` by the key bytes at and below `shift`, the bytes above
/// being equal, leaving the result in `items`; `scratch` is as long.
fn sort_in_place<T: Keyed>(items: &mut [T], scratch: &mut [T], mut shift: u32) {
    let buckets = loop {
        let buckets = Buckets::count(items, shift);
        if !buckets.single {
            break buckets;
        }
        if shift == 0 {
            return;
        }
        shift -= 8;
    };
    let ranges = buckets.scatter(items, scratch, shift);
    if shift == 0 {
        items.copy_from_slice(scratch);
        return;
    }
    for (start, end) in ranges {
        let (from, to) = (&mut scratch[start..end], &mut items[start..end]);
        if end - start > SMALL {
            sort_moving(from, to, shift - 8);
        } else {
            to.copy_from_slice(from);
            to.sort_unstable_by_key(T::key);
        }
    }
}

/// As [`sort_in_place`], for records in `from`, leaving the result in `to`.
/// Alternating the two buffers saves copying back after every byte.
fn sort_moving<T: Keyed>(from: &mut [T], to: &mut [T], mut shift: u32) {
    let buckets = loop {
        let buckets = Buckets::count(from, shift);
        if !buckets.single {
            break buckets;
        }
        if shift == 0 {
            to.copy_from_slice(from);
            return;
        }
        shift -= 8;
    };
    let ranges = buckets.scatter(from, to, shift);
    if shift == 0 {
        return;
    }
    for (start, end) in ranges {
        let (items, scratch) = (&mut to[start..end], &mut from[start..end]);
        if end - start > SMALL {
            sort_in_place(items, scratch, shift - 8);
        } else {
            items.sort_unstable_by_key(T::key);
        }
    }
}

/// The bits of `x` as an unsigned key with the same order as `x`
/// (`-0.0` sorts just before `+0.0`; NaN never reaches here).
pub(super) fn order_key(x: f64) -> u64 {
    let bits = x.to_bits();
    if bits >> 63 == 1 {
        !bits
    } else {
        bits | (1 << 63)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn check(mut items: Vec<(u64, u32)>) {
        let mut expected = items.clone();
        expected.sort_unstable();
        sort_keyed(&mut items);
        let keys: Vec<u64> = items.iter().map(|&(key, _)| key).collect();
        let expected_keys: Vec<u64> = expected.iter().map(|&(key, _)| key).collect();
        assert_eq!(keys, expected_keys);
        items.sort_unstable();
        assert_eq!(items, expected, "the sort must permute, not invent, pairs");
    }

    #[test]
    fn sorts_random_keys_of_every_width() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for bits in [1u32, 7, 8, 9, 20, 33, 63, 64] {
            for len in [0usize, 1, 2, 47, 48, 49, 1000, 20_000] {
                let mask = if bits == 64 {
                    u64::MAX
                } else {
                    (1 << bits) - 1
                };
                let items = (0..len)
                    .map(|i| (rng.random::<u64>() & mask, i as u32))
                    .collect();
                check(items);
            }
        }
    }

    #[test]
    fn sorts_clustered_keys_with_many_ties() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let items = (0..50_000)
            .map(|i| {
                let cluster = [0u64, 1 << 40, u64::MAX - 5][i % 3];
                (cluster + rng.random_range(0..4u64), i as u32)
            })
            .collect();
        check(items);
    }

    #[test]
    fn order_key_preserves_order() {
        let xs = [
            f64::MIN,
            -1e300,
            -1.0,
            -f64::MIN_POSITIVE,
            -0.0,
            0.0,
            5e-324,
            1.0,
            1e300,
            f64::MAX,
        ];
        for pair in xs.windows(2) {
            assert!(order_key(pair[0]) < order_key(pair[1]), "{pair:?}");
        }
    }
}
