//! Seeds: every random stream of a run derives from the run seed, the iteration, the
//! episode and the stream's purpose, so that a stream does not depend on what ran before
//! it (a resumed run draws the same numbers as an uninterrupted one).

/// The purposes of the random streams.
#[derive(Debug, Clone, Copy)]
#[repr(u64)]
pub enum Stream {
    /// The plant's initial-state noise.
    InitialState = 1,
    /// The controller: random and PD-noise actions, epsilon-greedy exploration.
    Control = 2,
    /// The planner's samples.
    Planner = 3,
    /// Model training (initialisation, shuffling, validation split).
    Train = 4,
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The seed of the episode (`iteration`, `episode`) of a run with seed `run_seed`; carried
/// by `episode_control_t.seed`.
pub fn episode_seed(run_seed: u64, iteration: i32, episode: i32) -> u64 {
    let mut h = splitmix64(run_seed);
    h = splitmix64(h ^ (iteration as i64 as u64));
    splitmix64(h ^ ((episode as i64 as u64) << 1))
}

/// The seed of one stream within an episode (or within an iteration, for training).
pub fn stream_seed(seed: u64, stream: Stream) -> u64 {
    splitmix64(seed ^ splitmix64(stream as u64))
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn seeds_differ_per_episode_and_stream() {
        let a = episode_seed(1, 1, 0);
        assert_ne!(a, episode_seed(1, 1, 1));
        assert_ne!(a, episode_seed(1, 2, 0));
        assert_ne!(a, episode_seed(2, 1, 0));
        assert_eq!(a, episode_seed(1, 1, 0));
        assert_ne!(stream_seed(a, Stream::Control), stream_seed(a, Stream::Planner));
    }
}
