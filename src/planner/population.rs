//! The population of K action sequences that random shooting and CEM evaluate: sampled,
//! clamped and rolled out through the model with the stage cost summed in the same pass,
//! one batched matrix product per layer and horizon step.
//!
//! The K sequences are cut into fixed blocks of rows that depend on K only. Each block
//! draws its samples from its own stream (seeded from the call's seed and the block's
//! index) and is rolled out on its own, so a block's numbers do not depend on which thread
//! computes it: with `threads > 1` the blocks are split across scoped threads and the
//! results are the same, bit for bit, as with one. Every buffer is owned here and reused
//! across calls; after the first call nothing allocates on one thread (with more, the
//! scoped threads and their queue of the blocks are made per call: about 25 µs on this
//! machine, measured, against a 1–3 ms rollout).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use rand::{RngCore, SeedableRng};
use rand_pcg::Pcg64Mcg;

use super::{Dynamics, Rollout};
use crate::cost::Cost;
use crate::model::mlp::with_wide_vectors;

/// Fewest rows per block: below this a block's product is too thin to be worth a thread.
const MIN_BLOCK_ROWS: usize = 64;
/// Most blocks per population (enough to share among a few cores).
const MAX_BLOCKS: usize = 8;

/// A sampler writes one action row (m values) for horizon step `t` from `rng`, finite
/// and within the planner's bounds.
pub(crate) trait Sampler: Sync {
    /// Fills `row` with the action of step `t`.
    fn sample(&self, rng: &mut Pcg64Mcg, t: usize, row: &mut [f32]);
}

/// One block of sequences and its rollout buffers.
#[derive(Debug)]
struct Block {
    /// Index of the block's first sequence in the population.
    start: usize,
    /// Sequences in the block.
    len: usize,
    /// Actions, step major: `seqs[(t · len + j) · m + d]`.
    seqs: Vec<f32>,
    /// Total cost V of each sequence.
    costs: Vec<f32>,
    rollout: Rollout,
}

impl Block {
    /// Draws the block's sequences from the stream of `seed` and block index `b`.
    #[inline(always)]
    fn sample<S: Sampler>(&mut self, seed: u64, b: usize, h: usize, m: usize, sampler: &S) {
        let mut rng = Pcg64Mcg::seed_from_u64(block_seed(seed, b));
        for t in 0..h {
            let rows = &mut self.seqs[t * self.len * m..(t + 1) * self.len * m];
            for row in rows.chunks_exact_mut(m) {
                sampler.sample(&mut rng, t, row);
            }
        }
    }
}

/// K sequences of H actions of dimension m, in blocks.
#[derive(Debug)]
pub(crate) struct Population {
    horizon: usize,
    m: usize,
    threads: usize,
    blocks: Vec<Block>,
    /// All K costs, gathered from the blocks after a rollout.
    costs: Vec<f32>,
}

/// Mixes a block index into a call's seed (SplitMix64's increment), so each block has its
/// own stream.
fn block_seed(seed: u64, block: usize) -> u64 {
    seed.wrapping_add((block as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

impl Population {
    /// A population of `k` sequences over `horizon` steps of `m` actions, evaluated on up
    /// to `threads` threads.
    pub(crate) fn new(k: usize, horizon: usize, m: usize, threads: usize) -> Population {
        let n_blocks = k.div_ceil(MIN_BLOCK_ROWS).clamp(1, MAX_BLOCKS);
        let base = k / n_blocks;
        let extra = k % n_blocks;
        let mut blocks = Vec::with_capacity(n_blocks);
        let mut start = 0;
        for b in 0..n_blocks {
            let len = base + usize::from(b < extra);
            blocks.push(Block {
                start,
                len,
                seqs: vec![0.0; horizon * len * m],
                costs: vec![0.0; len],
                rollout: Rollout::default(),
            });
            start += len;
        }
        Population {
            horizon,
            m,
            threads: threads.max(1),
            blocks,
            costs: vec![0.0; k],
        }
    }

    /// Samples every sequence with `sampler` (block b from the stream of `seed` and b) and
    /// rolls them out from `x0`; afterwards
    /// [`Population::costs`] holds each sequence's V (+inf when not finite).
    pub(crate) fn sample_and_evaluate<S: Sampler>(
        &mut self,
        model: &dyn Dynamics,
        cost: &Cost,
        x0: &[f32],
        seed: u64,
        sampler: &S,
    ) {
        let (h, m) = (self.horizon, self.m);
        let work = |b: usize, block: &mut Block| {
            with_wide_vectors(
                #[inline(always)]
                || block.sample(seed, b, h, m, sampler),
            );
            block.rollout.costs(
                model,
                cost,
                x0,
                &block.seqs,
                block.len,
                h,
                m,
                &mut block.costs,
            );
        };
        let threads = self.threads.min(self.blocks.len());
        if threads <= 1 {
            for (b, block) in self.blocks.iter_mut().enumerate() {
                work(b, block);
            }
        } else {
            // Each thread takes the next untaken block until none is left, so a thread
            // that the OS holds back (a busy machine) does not hold the plan back. Which
            // thread computes a block does not change its numbers.
            let queue: Vec<Mutex<(usize, &mut Block)>> =
                self.blocks.iter_mut().enumerate().map(Mutex::new).collect();
            let next = AtomicUsize::new(0);
            let drain = || loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(cell) = queue.get(i) else { break };
                // Only this thread ever locks block i (the counter hands it out once).
                if let Ok(mut guard) = cell.lock() {
                    let (b, block) = &mut *guard;
                    work(*b, block);
                }
            };
            std::thread::scope(|scope| {
                for _ in 1..threads {
                    scope.spawn(drain);
                }
                drain();
            });
        }
        for block in &self.blocks {
            self.costs[block.start..block.start + block.len].copy_from_slice(&block.costs);
        }
    }

    /// The total cost of each sequence after [`Population::sample_and_evaluate`].
    pub(crate) fn costs(&self) -> &[f32] {
        &self.costs
    }

    /// The action of sequence `j` at step `t` (m values).
    pub(crate) fn action(&self, j: usize, t: usize) -> &[f32] {
        let b = self.block_of(j);
        let block = &self.blocks[b];
        let i = t * block.len + (j - block.start);
        &block.seqs[i * self.m..(i + 1) * self.m]
    }

    fn block_of(&self, j: usize) -> usize {
        self.blocks
            .partition_point(|block| block.start + block.len <= j)
            .min(self.blocks.len() - 1)
    }
}

/// Uniform samples in [0, 1) from one 64-bit draw per pair (two 24-bit mantissas), half
/// the generator calls of one draw per value.
pub(crate) fn uniform_pair(rng: &mut Pcg64Mcg) -> (f32, f32) {
    const SCALE: f32 = 1.0 / (1u32 << 24) as f32;
    let r = rng.next_u64();
    (
        ((r >> 40) as u32) as f32 * SCALE,
        (((r >> 8) & 0xFF_FFFF) as u32) as f32 * SCALE,
    )
}
