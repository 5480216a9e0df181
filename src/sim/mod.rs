//! The MuJoCo plant ([`plant`]) and, later, the `mbmpc sim` process around it.

pub mod plant;

pub use plant::{
    measure_targets, state_vector, Noise, Observation, Plant, PlantConfig, PlantError,
};
