//! The MuJoCo plant ([`plant`]) and the `mbmpc sim` process around it ([`process`]).

pub mod plant;
pub mod process;

pub use plant::{
    measure_targets, state_vector, Noise, Observation, Plant, PlantConfig, PlantError,
};
