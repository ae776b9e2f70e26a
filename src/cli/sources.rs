//! The options every command that reads sweeps shares: which topic holds them and which
//! frames are the map, the SDV and the LiDAR (docs/LOG_FORMAT.md, "Frames and poses").

use clap::Args;

use crate::log::read::{FrameOptions, ReadOptions};

#[derive(Args, Clone, Debug, Default)]
pub struct SourceArgs {
    /// The point-cloud topic (default: `/lidar`, else the first point-cloud topic).
    #[arg(long, value_name = "TOPIC")]
    pub lidar_topic: Option<String>,
    /// The map frame of the log's transforms (default: the first of map, odom, world it names).
    #[arg(long, value_name = "FRAME")]
    pub map_frame: Option<String>,
    /// The SDV's frame (default: the first of ego, base_link, base_footprint the log names).
    #[arg(long, value_name = "FRAME")]
    pub base_frame: Option<String>,
    /// The frame the sweeps are in, whatever their frame_id says (default: each sweep's own).
    #[arg(long, value_name = "FRAME")]
    pub lidar_frame: Option<String>,
}

impl SourceArgs {
    pub fn frames(&self) -> FrameOptions {
        FrameOptions {
            map_frame: self.map_frame.clone(),
            base_frame: self.base_frame.clone(),
            lidar_frame: self.lidar_frame.clone(),
        }
    }

    /// `base` with this topic and these frames.
    pub fn apply(&self, base: ReadOptions) -> ReadOptions {
        ReadOptions { lidar_topic: self.lidar_topic.clone(), frames: self.frames(), ..base }
    }

    pub fn read_options(&self) -> ReadOptions {
        self.apply(ReadOptions::default())
    }
}
