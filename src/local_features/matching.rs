//! Brute-force descriptor matching with Lowe's ratio test.
//!
//! Squared distances are computed as |q|^2 + |t|^2 - 2 q.t in f32. For
//! 128-byte descriptors every partial sum is an integer below 2^24, so the
//! f32 arithmetic is exact and the result equals the integer distance.

const DIM: usize = 128;
/// Train descriptors per block (128 * 512 B = 64 KiB of f32): a block stays
/// in cache while every query streams past it.
const TRAIN_BLOCK: usize = 128;
/// Train descriptors scored together against one query, so that each query
/// chunk loaded into registers is reused.
const LANES: usize = 4;
const CHUNK: usize = 4;

type Desc = [f32; DIM];

/// For each descriptor of `query`, its nearest and second-nearest neighbour in `train` by L2 distance;
/// kept when nearest < ratio * second. Returns (query index, train index) pairs. Empty if train has < 2.
pub fn ratio_matches(query: &[[u8; 128]], train: &[[u8; 128]], ratio: f32) -> Vec<(usize, usize)> {
    if train.len() < 2 || query.is_empty() || ratio.is_nan() || ratio <= 0.0 {
        return Vec::new();
    }
    let q = to_f32(query);
    let t = to_f32(train);
    let q_norms: Vec<f32> = q.iter().map(|d| dot(d, d)).collect();
    let t_norms: Vec<f32> = t.iter().map(|d| dot(d, d)).collect();

    let mut best = vec![Nearest::default(); q.len()];
    for (block_index, block) in t.chunks(TRAIN_BLOCK).enumerate() {
        let first = block_index * TRAIN_BLOCK;
        let norms = &t_norms[first..first + block.len()];
        let mut q_pairs = q.chunks_exact(2).zip(q_norms.chunks_exact(2));
        let mut best_pairs = best.chunks_exact_mut(2);
        for ((qd, qn), nearest) in (&mut q_pairs).zip(&mut best_pairs) {
            scan_block_pair(
                [&qd[0], &qd[1]],
                [qn[0], qn[1]],
                block,
                norms,
                first,
                nearest,
            );
        }
        if let (Some(qd), Some(&qn), Some(nearest)) = (q.last(), q_norms.last(), best.last_mut()) {
            if q.len() % 2 == 1 {
                scan_block(qd, qn, block, norms, first, nearest);
            }
        }
    }

    // nearest < ratio * second  <=>  d1 < ratio^2 * d2 on squared distances.
    let ratio2 = f64::from(ratio) * f64::from(ratio);
    best.iter()
        .enumerate()
        .filter(|(_, n)| f64::from(n.first) < ratio2 * f64::from(n.second))
        .map(|(i, n)| (i, n.index))
        .collect()
}

/// The two smallest squared distances seen so far and the index of the first.
#[derive(Clone, Copy, Debug)]
struct Nearest {
    first: f32,
    second: f32,
    index: usize,
}

impl Default for Nearest {
    fn default() -> Self {
        Self {
            first: f32::INFINITY,
            second: f32::INFINITY,
            index: 0,
        }
    }
}

impl Nearest {
    /// Strict comparison: among equal distances the lowest index wins and the
    /// tie lands in `second`, so an ambiguous match fails the ratio test.
    fn offer(&mut self, distance: f32, index: usize) {
        if distance < self.first {
            self.second = self.first;
            self.first = distance;
            self.index = index;
        } else if distance < self.second {
            self.second = distance;
        }
    }
}

fn to_f32(descriptors: &[[u8; 128]]) -> Vec<Desc> {
    descriptors.iter().map(|d| d.map(f32::from)).collect()
}

/// One (odd, last) query against one block.
fn scan_block(
    q: &Desc,
    q_norm: f32,
    block: &[Desc],
    norms: &[f32],
    first: usize,
    nearest: &mut Nearest,
) {
    for (k, t) in block.iter().enumerate() {
        nearest.offer(q_norm + norms[k] - 2.0 * dot(q, t), first + k);
    }
}

/// Two queries against one block: every train chunk loaded is used twice.
fn scan_block_pair(
    q: [&Desc; 2],
    q_norm: [f32; 2],
    block: &[Desc],
    norms: &[f32],
    first: usize,
    nearest: &mut [Nearest],
) {
    let mut groups = block.chunks_exact(LANES);
    let mut offset = 0;
    for group in &mut groups {
        let dots = dot_pair_lanes(q, [&group[0], &group[1], &group[2], &group[3]]);
        for ((dots_q, &qn), near) in dots.iter().zip(&q_norm).zip(nearest.iter_mut()) {
            for (k, d) in dots_q.iter().enumerate() {
                near.offer(qn + norms[offset + k] - 2.0 * d, first + offset + k);
            }
        }
        offset += LANES;
    }
    for (k, t) in groups.remainder().iter().enumerate() {
        for ((qd, &qn), near) in q.iter().zip(&q_norm).zip(nearest.iter_mut()) {
            near.offer(
                qn + norms[offset + k] - 2.0 * dot(qd, t),
                first + offset + k,
            );
        }
    }
}

/// Two queries against `LANES` train descriptors; independent accumulators
/// per pair let the compiler keep everything in vector registers.
fn dot_pair_lanes(q: [&Desc; 2], t: [&Desc; LANES]) -> [[f32; LANES]; 2] {
    let mut acc = [[[0.0f32; CHUNK]; LANES]; 2];
    for c in 0..DIM / CHUNK {
        let range = c * CHUNK..(c + 1) * CHUNK;
        for (acc_q, qd) in acc.iter_mut().zip(&q) {
            let qc = &qd[range.clone()];
            for (a, tk) in acc_q.iter_mut().zip(&t) {
                for ((s, &x), &y) in a.iter_mut().zip(qc).zip(&tk[range.clone()]) {
                    *s += x * y;
                }
            }
        }
    }
    acc.map(|acc_q| acc_q.map(|a| a.iter().sum()))
}

fn dot(a: &Desc, b: &Desc) -> f32 {
    let mut acc = [0.0f32; CHUNK];
    for (ac, bc) in a.chunks_exact(CHUNK).zip(b.chunks_exact(CHUNK)) {
        for ((s, &x), &y) in acc.iter_mut().zip(ac).zip(bc) {
            *s += x * y;
        }
    }
    acc.iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::local_features::rng::SplitMix64 as Rng;

    fn random_descriptors(n: usize, rng: &mut Rng) -> Vec<[u8; 128]> {
        (0..n)
            .map(|_| std::array::from_fn(|_| rng.below(256) as u8))
            .collect()
    }

    fn brute_force_sq(a: &[u8; 128], b: &[u8; 128]) -> u32 {
        a.iter()
            .zip(b)
            .map(|(&x, &y)| (i32::from(x) - i32::from(y)).pow(2) as u32)
            .sum()
    }

    #[test]
    fn finds_shuffled_noisy_copies() {
        let mut rng = Rng(42);
        let query = random_descriptors(300, &mut rng);
        // Fisher-Yates permutation; train[perm[i]] = noisy query[i].
        let mut perm: Vec<usize> = (0..query.len()).collect();
        for i in (1..perm.len()).rev() {
            perm.swap(i, rng.below(i + 1));
        }
        let mut train = vec![[0u8; 128]; query.len()];
        for (i, &p) in perm.iter().enumerate() {
            train[p] =
                query[i].map(|v| (i32::from(v) + rng.below(11) as i32 - 5).clamp(0, 255) as u8);
        }
        let matches = ratio_matches(&query, &train, 0.8);
        assert_eq!(matches.len(), query.len());
        for &(qi, ti) in &matches {
            assert_eq!(ti, perm[qi]);
        }
    }

    #[test]
    fn distances_match_integer_brute_force() {
        let mut rng = Rng(7);
        let query = random_descriptors(37, &mut rng);
        let train = random_descriptors(301, &mut rng);
        let matches = ratio_matches(&query, &train, 1.0);
        for (qi, q) in query.iter().enumerate() {
            let mut d: Vec<(u32, usize)> = train
                .iter()
                .enumerate()
                .map(|(i, t)| (brute_force_sq(q, t), i))
                .collect();
            d.sort();
            let found = matches.iter().find(|m| m.0 == qi);
            if d[0].0 < d[1].0 {
                assert_eq!(found, Some(&(qi, d[0].1)));
            } else {
                assert_eq!(found, None);
            }
        }
    }

    #[test]
    fn ambiguous_and_degenerate_inputs() {
        let mut rng = Rng(9);
        let base = random_descriptors(3, &mut rng);
        // Two identical train descriptors: nearest == second, rejected.
        let train = vec![base[0], base[0], base[1]];
        let query = vec![base[0], base[1]];
        assert_eq!(ratio_matches(&query, &train, 0.8), vec![(1, 2)]);

        assert!(ratio_matches(&query, &train[..1], 0.8).is_empty());
        assert!(ratio_matches(&[], &train, 0.8).is_empty());
        assert!(ratio_matches(&query, &train, f32::NAN).is_empty());
        assert!(ratio_matches(&query, &train, -1.0).is_empty());
        // Exact self match is kept when the runner-up is farther.
        assert_eq!(
            ratio_matches(&base, &base, 0.8),
            vec![(0, 0), (1, 1), (2, 2)]
        );
    }
}
