//! mbmpc: model-based reinforcement learning with MPC over a learned neural dynamics
//! model (Kivi's thesis, after Nagabandi et al. 2017 and Chua et al. 2018), built as LCM
//! processes around a MuJoCo plant. See ARCHITECTURE.md for where to start reading.

pub mod cost;
pub mod lcm;
pub mod msg;
pub mod model;
pub mod planner;
pub mod sim;

/// Message types generated from `tests/lcmtypes/*.lcm`, for the lcm-gen parity tests.
#[doc(hidden)]
pub mod test_lcmtypes {
    #![allow(clippy::all, non_camel_case_types, dead_code)]
    include!(concat!(env!("OUT_DIR"), "/test_lcmtypes.rs"));
}
