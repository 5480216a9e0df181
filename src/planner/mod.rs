//! MPC planners over the learned model. (Placeholder.)
