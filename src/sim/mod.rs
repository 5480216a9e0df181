//! The MuJoCo plant and the `mbmpc sim` process. (Placeholder.)
