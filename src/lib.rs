//! mbmpc: model-based reinforcement learning with MPC over a learned neural dynamics
//! model (Kivi's thesis, after Nagabandi et al. 2017 and Chua et al. 2018), built as LCM
//! processes around a MuJoCo plant. See ARCHITECTURE.md for where to start reading.

pub mod bench;
pub mod cli;
pub mod config;
pub mod control;
pub mod controller;
pub mod cost;
pub mod dataset;
pub mod evaluate;
pub mod fmu;
pub mod fsutil;
pub mod host;
pub mod lcm;
pub mod logger;
pub mod model;
pub mod msg;
pub mod planner;
pub mod play;
pub mod proc;
pub mod record;
pub mod report;
pub mod run;
pub mod seeds;
pub mod sim;
pub mod sweep;
pub mod task;
pub mod train_cmd;

/// Message types generated from `tests/lcmtypes/*.lcm`, for the lcm-gen parity tests.
#[doc(hidden)]
pub mod test_lcmtypes {
    #![allow(clippy::all, non_camel_case_types, dead_code)]
    include!(concat!(env!("OUT_DIR"), "/test_lcmtypes.rs"));
}
