//! The flight recorder (MCAP) and its plots.

pub mod cli;
