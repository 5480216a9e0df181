//! The population of K action sequences that random shooting and CEM evaluate: sampled,
//! clamped and rolled out through the model with the stage cost summed in the same pass,
//! one batched matrix product per layer and horizon step (see [`super::rollout`]).
//!
//! The K sequences are cut into fixed blocks of [`BLOCK_ROWS`] rows (the last one
//! shorter), small enough that a block's states, activations and the weights stay in L1
//! through all H steps. Each block draws its samples from its own stream (seeded from the
//! call's seed and the block's index) and is rolled out on its own, so a block's numbers
//! do not depend on which thread computes it: with `threads > 1` the threads of the
//! planner's [`Pool`] take the next untaken block until none is left, and the results are
//! the same, bit for bit, as with one. Every buffer is owned here and reused across calls;
//! after the first call nothing allocates.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard};

use rand::{Error as RandError, RngCore};

use super::pool::Pool;
use super::rollout::{Scratch, StepModel};
use crate::cost::Cost;
use crate::model::mlp::with_wide_vectors;

/// Rows per block: 48 rows' states, hidden activations and next states (≈ 24 KB for the
/// insertion model) stay in L1 with the weights, and 48 is a multiple of the tiled
/// kernel's 6 and 12 row tiles.
pub const BLOCK_ROWS: usize = 48;

/// Lanes of the sampling generator: one 512-bit vector of 32-bit words.
pub(crate) const LANES: usize = 16;

/// A sampler writes the actions of horizon step `t` for a batch of rows (`rows` holds
/// n × m values), finite and within the planner's bounds.
pub(crate) trait Sampler: Sync {
    /// Fills `rows` with the actions of step `t`; `prev` holds the same rows' actions of
    /// step `t − 1` (empty at `t = 0`).
    fn fill(&self, rng: &mut Lanes, t: usize, prev: &[f32], rows: &mut [f32]);
}

/// Sixteen xoshiro128++ generators side by side (Blackman and Vigna 2018), stepped
/// together so that the compiler keeps each of the four state words in one vector
/// register: one step gives 16 independent 32-bit words.
#[derive(Clone, Debug)]
pub(crate) struct Lanes {
    s: [[u32; LANES]; 4],
    /// Words of the last step not yet handed out by [`RngCore`].
    buf: [u32; LANES],
    used: usize,
}

impl Lanes {
    /// Sixteen streams seeded from `seed` through SplitMix64.
    pub(crate) fn new(seed: u64) -> Lanes {
        let mut z = seed;
        let mut next = || {
            z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut x = z;
            x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            x ^ (x >> 31)
        };
        let mut s = [[0u32; LANES]; 4];
        // Lane by lane across the four state words.
        #[allow(clippy::needless_range_loop)]
        for l in 0..LANES {
            let (a, b) = (next(), next());
            s[0][l] = a as u32;
            s[1][l] = (a >> 32) as u32;
            s[2][l] = b as u32;
            // xoshiro's state must not be all zero.
            s[3][l] = ((b >> 32) as u32) | u32::from(a == 0 && b >> 32 == 0);
        }
        Lanes {
            s,
            buf: [0; LANES],
            used: LANES,
        }
    }

    /// One step of every lane.
    #[inline(always)]
    pub(crate) fn next_words(&mut self) -> [u32; LANES] {
        let [s0, s1, s2, s3] = &mut self.s;
        let mut out = [0u32; LANES];
        for l in 0..LANES {
            out[l] = s0[l].wrapping_add(s3[l]).rotate_left(7).wrapping_add(s0[l]);
            let t = s1[l] << 9;
            s2[l] ^= s0[l];
            s3[l] ^= s1[l];
            s1[l] ^= s2[l];
            s0[l] ^= s3[l];
            s2[l] ^= t;
            s3[l] = s3[l].rotate_left(11);
        }
        out
    }

    /// Sixteen uniform samples in [0, 1), from the top 24 bits of each word.
    #[inline(always)]
    pub(crate) fn next_unit(&mut self) -> [f32; LANES] {
        const SCALE: f32 = 1.0 / (1u32 << 24) as f32;
        let w = self.next_words();
        let mut out = [0f32; LANES];
        for l in 0..LANES {
            // Through i32: the signed conversion is one vector instruction everywhere.
            out[l] = ((w[l] >> 8) as i32) as f32 * SCALE;
        }
        out
    }
}

/// One word at a time, for samplers that draw through `rand`'s distributions.
impl RngCore for Lanes {
    fn next_u32(&mut self) -> u32 {
        if self.used == LANES {
            self.buf = self.next_words();
            self.used = 0;
        }
        self.used += 1;
        self.buf[self.used - 1]
    }

    fn next_u64(&mut self) -> u64 {
        u64::from(self.next_u32()) | (u64::from(self.next_u32()) << 32)
    }

    fn fill_bytes(&mut self, dest: &mut [u8]) {
        for chunk in dest.chunks_mut(4) {
            let w = self.next_u32().to_le_bytes();
            chunk.copy_from_slice(&w[..chunk.len()]);
        }
    }

    fn try_fill_bytes(&mut self, dest: &mut [u8]) -> Result<(), RandError> {
        self.fill_bytes(dest);
        Ok(())
    }
}

/// One block of sequences.
#[derive(Debug)]
struct Block {
    /// Sequences in the block.
    len: usize,
    /// Actions, step major: `seqs[(t · len + j) · m + d]`.
    seqs: Vec<f32>,
    /// Total cost V of each sequence.
    costs: Vec<f32>,
}

/// K sequences of H actions of dimension m, in blocks.
#[derive(Debug)]
pub(crate) struct Population {
    horizon: usize,
    m: usize,
    blocks: Vec<Mutex<Block>>,
    /// Rollout buffers, one per thread of the pool.
    scratch: Vec<Mutex<Scratch>>,
    pool: Pool,
    /// All K costs, gathered from the blocks after a rollout.
    costs: Vec<f32>,
    /// Whether every thread's rollout buffers have been sized.
    warmed: bool,
}

/// Mixes a block index into a call's seed (SplitMix64's increment), so each block has its
/// own stream.
fn block_seed(seed: u64, block: usize) -> u64 {
    seed.wrapping_add((block as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Population {
    /// A population of `k` sequences over `horizon` steps of `m` actions, evaluated on up
    /// to `threads` threads.
    pub(crate) fn new(k: usize, horizon: usize, m: usize, threads: usize) -> Population {
        let n_blocks = k.div_ceil(BLOCK_ROWS).max(1);
        let blocks: Vec<Mutex<Block>> = (0..n_blocks)
            .map(|b| {
                let len = BLOCK_ROWS.min(k - (b * BLOCK_ROWS).min(k));
                Mutex::new(Block {
                    len,
                    seqs: vec![0.0; horizon * len * m],
                    costs: vec![0.0; len],
                })
            })
            .collect();
        let pool = Pool::new(threads.clamp(1, n_blocks));
        Population {
            horizon,
            m,
            scratch: (0..pool.threads())
                .map(|_| Mutex::new(Scratch::default()))
                .collect(),
            blocks,
            pool,
            costs: vec![0.0; k],
            warmed: false,
        }
    }

    /// Samples every sequence with `sampler` (block b from the stream of `seed` and b) and
    /// rolls them out from `x0` through `model`; afterwards [`Population::costs`] holds
    /// each sequence's V (+inf when not finite).
    pub(crate) fn sample_and_evaluate<S: Sampler>(
        &mut self,
        model: StepModel<'_>,
        cost: &Cost,
        x0: &[f32],
        seed: u64,
        sampler: &S,
    ) {
        let (h, m) = (self.horizon, self.m);
        if !self.warmed {
            // Size every thread's buffers with one block now: blocks go to whichever
            // thread is free, so on a busy machine a thread may get none in the first
            // call and would otherwise grow its buffers (allocate) in a later one.
            if let Some(cell) = self.blocks.first_mut() {
                let block = cell.get_mut().unwrap_or_else(|e| e.into_inner());
                for sc in &mut self.scratch {
                    let sc = sc.get_mut().unwrap_or_else(|e| e.into_inner());
                    model.costs(cost, x0, &block.seqs, block.len, h, m, &mut block.costs, sc);
                }
            }
            self.warmed = true;
        }
        let next = AtomicUsize::new(0);
        let (blocks, scratch) = (&self.blocks, &self.scratch);
        // Each thread takes the next untaken block until none is left, so a thread that
        // the OS holds back (a busy machine) does not hold the plan back. Which thread
        // computes a block does not change its numbers.
        let job = |thread: usize| {
            let mut sc = lock(&scratch[thread]);
            loop {
                let b = next.fetch_add(1, Ordering::Relaxed);
                let Some(cell) = blocks.get(b) else { break };
                let block = &mut *lock(cell);
                with_wide_vectors(
                    #[inline(always)]
                    || {
                        let mut rng = Lanes::new(block_seed(seed, b));
                        let nm = block.len * m;
                        for t in 0..h {
                            let (done, rest) = block.seqs.split_at_mut(t * nm);
                            let prev = &done[done.len().saturating_sub(nm)..];
                            sampler.fill(&mut rng, t, prev, &mut rest[..nm]);
                        }
                    },
                );
                model.costs(
                    cost,
                    x0,
                    &block.seqs,
                    block.len,
                    h,
                    m,
                    &mut block.costs,
                    &mut sc,
                );
            }
        };
        self.pool.run(&job);
        let mut start = 0;
        for cell in &mut self.blocks {
            let block = cell.get_mut().unwrap_or_else(|e| e.into_inner());
            self.costs[start..start + block.len].copy_from_slice(&block.costs);
            start += block.len;
        }
    }

    /// The total cost of each sequence after [`Population::sample_and_evaluate`].
    pub(crate) fn costs(&self) -> &[f32] {
        &self.costs
    }

    /// Copies sequence `j` (H × m, step major) into `out`.
    pub(crate) fn sequence(&mut self, j: usize, out: &mut [f32]) {
        let m = self.m;
        let Some(cell) = self.blocks.get_mut(j / BLOCK_ROWS) else {
            return;
        };
        let block = cell.get_mut().unwrap_or_else(|e| e.into_inner());
        let r = j % BLOCK_ROWS;
        for (t, dst) in out.chunks_exact_mut(m).take(self.horizon).enumerate() {
            let i = t * block.len + r;
            dst.copy_from_slice(&block.seqs[i * m..(i + 1) * m]);
        }
    }

    /// Copies the first action of sequence `j` (m values) into `out`.
    pub(crate) fn first_action(&mut self, j: usize, out: &mut [f32]) {
        let m = self.m;
        if let Some(cell) = self.blocks.get_mut(j / BLOCK_ROWS) {
            let block = cell.get_mut().unwrap_or_else(|e| e.into_inner());
            let r = j % BLOCK_ROWS;
            out[..m].copy_from_slice(&block.seqs[r * m..(r + 1) * m]);
        }
    }

    /// Rollout buffers of the calling thread, for rollouts outside the population.
    pub(crate) fn scratch(&mut self) -> &mut Scratch {
        self.scratch[0].get_mut().unwrap_or_else(|e| e.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lanes_are_uniform_and_differ() {
        let mut rng = Lanes::new(3);
        let mut sum = [0f64; LANES];
        let n = 4000;
        for _ in 0..n {
            let u = rng.next_unit();
            for (s, v) in sum.iter_mut().zip(u) {
                assert!((0.0..1.0).contains(&v));
                *s += f64::from(v);
            }
        }
        for s in sum {
            assert!((s / n as f64 - 0.5).abs() < 0.03, "{}", s / n as f64);
        }
        let (a, b) = (Lanes::new(3).next_words(), Lanes::new(4).next_words());
        assert_ne!(a, b);
        assert!(a.iter().skip(1).any(|w| *w != a[0]));
    }
}
