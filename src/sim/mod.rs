//! The fleet simulator: real traffic from Eclipse SUMO, simulated LiDAR, ground truth.

pub mod fcd;
pub mod fleet;
pub mod lidar;
pub mod net;
pub mod sumo;
