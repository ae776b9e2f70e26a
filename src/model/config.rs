//! The network's shape: [`ModelConfig`] (presets, validation against the raster presets)
//! and the layer list it implies ([`layers`]: parameter names, shapes and strides).

use serde::{Deserialize, Serialize};

use crate::raster::RasterConfig;

/// Stages per backbone: the header merges the first three exactly ([`super::ops::merge`]); each
/// stage past them is added into the one before it ([`super::ops::add_up2`]).
pub const MIN_STAGES: usize = 3;
pub const MAX_STAGES: usize = 6;

/// The network's shape. Stored beside the weights.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Rasterization preset: `paper` or `small` ([`RasterConfig`]).
    pub raster: String,
    /// De, channels of E (paper: 64).
    pub embedding_dim: usize,
    /// Channels of the LiDAR backbone's stages (at 1/2, 1/4, 1/8, ... of the input; at
    /// least 3 stages, as many as the map backbone's).
    pub lidar_widths: Vec<usize>,
    /// Channels of the map backbone's stages.
    pub map_widths: Vec<usize>,
    /// Channels of the header's hidden layer.
    pub header_width: usize,
    /// Which inputs the network reads (the input ablation turns one off).
    pub use_lidar: bool,
    pub use_map: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("unknown preset `{0}` (expected `paper` or `small`)")]
    UnknownPreset(String),
    #[error("the network needs at least one input (LiDAR or map)")]
    NoInput,
    #[error(
        "output grid {rows} x {cols} must be a multiple of 4 (the header merges 1/1, 1/2 and 1/4 of it exactly)"
    )]
    GridNotDivisible { rows: usize, cols: usize },
    #[error("the backbones have {lidar} and {map} stages: they need the same number, {MIN_STAGES} to {MAX_STAGES}")]
    Stages { lidar: usize, map: usize },
    #[error("every layer needs at least one channel: {0} is 0")]
    ZeroWidth(&'static str),
}

impl ModelConfig {
    /// The paper's sizes: De = 64 on the `paper` raster preset.
    pub fn paper() -> ModelConfig {
        ModelConfig {
            raster: "paper".into(),
            embedding_dim: 64,
            lidar_widths: vec![32, 64, 128, 128],
            map_widths: vec![16, 32, 64, 64],
            header_width: 64,
            use_lidar: true,
            use_map: true,
        }
    }

    /// A tiny network on the `small` raster preset, for tests.
    pub fn small() -> ModelConfig {
        ModelConfig {
            raster: "small".into(),
            embedding_dim: 16,
            lidar_widths: vec![8, 16, 16, 16],
            map_widths: vec![4, 8, 8, 8],
            header_width: 16,
            use_lidar: true,
            use_map: true,
        }
    }

    pub fn preset(name: &str) -> std::result::Result<ModelConfig, ConfigError> {
        match name {
            "paper" => Ok(ModelConfig::paper()),
            "small" => Ok(ModelConfig::small()),
            other => Err(ConfigError::UnknownPreset(other.to_string())),
        }
    }

    pub fn raster_config(&self) -> std::result::Result<RasterConfig, ConfigError> {
        let cfg = match self.raster.as_str() {
            "paper" => RasterConfig::paper(),
            "small" => RasterConfig::small(),
            other => return Err(ConfigError::UnknownPreset(other.to_string())),
        };
        Ok(cfg)
    }

    pub fn validate(&self) -> std::result::Result<RasterConfig, ConfigError> {
        if !self.use_lidar && !self.use_map {
            return Err(ConfigError::NoInput);
        }
        let (lidar, map) = (self.lidar_widths.len(), self.map_widths.len());
        if lidar != map || !(MIN_STAGES..=MAX_STAGES).contains(&lidar) {
            return Err(ConfigError::Stages { lidar, map });
        }
        if self.lidar_widths.contains(&0) {
            return Err(ConfigError::ZeroWidth("a LiDAR stage's width"));
        }
        if self.map_widths.contains(&0) {
            return Err(ConfigError::ZeroWidth("a map stage's width"));
        }
        if self.header_width == 0 {
            return Err(ConfigError::ZeroWidth("the header's width"));
        }
        if self.embedding_dim == 0 {
            return Err(ConfigError::ZeroWidth("the embedding size De"));
        }
        let r = self.raster_config()?;
        if r.output.rows % 4 != 0 || r.output.cols % 4 != 0 {
            return Err(ConfigError::GridNotDivisible { rows: r.output.rows, cols: r.output.cols });
        }
        Ok(r)
    }

    /// Stages per backbone.
    pub fn stages(&self) -> usize {
        self.lidar_widths.len()
    }

    /// Which inputs, in words (`lidar+map`, `lidar`, `map`).
    pub fn inputs_name(&self) -> &'static str {
        match (self.use_lidar, self.use_map) {
            (true, true) => "lidar+map",
            (true, false) => "lidar",
            (false, true) => "map",
            (false, false) => "none",
        }
    }
}

/// One convolution of the network: its parameter names, shape and stride.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layer {
    pub name: String,
    pub c_in: usize,
    pub c_out: usize,
    pub kernel: usize,
    pub stride: usize,
}

/// Every convolution of a backbone named `prefix`, in forward order: two 3x3 per stage,
/// then its parts of the header's first 1x1 convolution, one per stage
/// (`{prefix}.header{s}`).
fn backbone_layers(prefix: &str, c_in: usize, widths: &[usize], header: usize) -> Vec<Layer> {
    let mut out = Vec::new();
    let mut c = c_in;
    for (s, &w) in widths.iter().enumerate() {
        out.push(Layer { name: format!("{prefix}.stage{s}.down"), c_in: c, c_out: w, kernel: 3, stride: 2 });
        out.push(Layer { name: format!("{prefix}.stage{s}.conv"), c_in: w, c_out: w, kernel: 3, stride: 1 });
        c = w;
    }
    for (s, &w) in widths.iter().enumerate() {
        out.push(Layer { name: format!("{prefix}.header{s}"), c_in: w, c_out: header, kernel: 1, stride: 1 });
    }
    out
}

/// The network's layers for a config (LiDAR backbone, map backbone, header).
pub fn layers(cfg: &ModelConfig, raster: &RasterConfig) -> Vec<Layer> {
    let mut out = Vec::new();
    if cfg.use_lidar {
        out.extend(backbone_layers("lidar", raster.lidar_channels(), &cfg.lidar_widths, cfg.header_width));
    }
    if cfg.use_map {
        out.extend(backbone_layers(
            "map",
            crate::raster::MapChannel::ALL.len(),
            &cfg.map_widths,
            cfg.header_width,
        ));
    }
    out.push(Layer {
        name: "header.embedding".into(),
        c_in: cfg.header_width,
        c_out: cfg.embedding_dim,
        kernel: 1,
        stride: 1,
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_refuses_unequal_stages_and_empty_layers() {
        assert!(ModelConfig::small().validate().is_ok());
        assert!(ModelConfig::paper().validate().is_ok());
        let bad = ModelConfig { map_widths: vec![4, 8, 8], ..ModelConfig::small() };
        assert!(matches!(bad.validate(), Err(ConfigError::Stages { lidar: 4, map: 3 })));
        let few = ModelConfig { lidar_widths: vec![8, 16], map_widths: vec![4, 8], ..ModelConfig::small() };
        assert!(matches!(few.validate(), Err(ConfigError::Stages { lidar: 2, map: 2 })));
        let zero = ModelConfig { map_widths: vec![4, 0, 8, 8], ..ModelConfig::small() };
        assert!(matches!(zero.validate(), Err(ConfigError::ZeroWidth(_))));
        let none = ModelConfig { use_lidar: false, use_map: false, ..ModelConfig::small() };
        assert!(matches!(none.validate(), Err(ConfigError::NoInput)));
        assert!(matches!(ModelConfig::preset("huge"), Err(ConfigError::UnknownPreset(_))));
    }

    #[test]
    fn layers_are_two_convolutions_per_stage_then_the_header() {
        let cfg = ModelConfig::small();
        let raster = cfg.validate().unwrap();
        let layers = layers(&cfg, &raster);
        // Per backbone: down and conv per stage, then a header part per stage; then E.
        assert_eq!(layers.len(), 2 * (3 * cfg.stages()) + 1);
        assert_eq!(layers[0].name, "lidar.stage0.down");
        assert_eq!((layers[0].c_in, layers[0].stride), (raster.lidar_channels(), 2));
        assert_eq!(layers[1].name, "lidar.stage0.conv");
        assert_eq!(layers[1].stride, 1);
        let last = layers.last().unwrap();
        assert_eq!((last.name.as_str(), last.c_in, last.c_out), ("header.embedding", 16, 16));
        let map_only = ModelConfig { use_lidar: false, ..cfg };
        let map_layers = super::layers(&map_only, &map_only.validate().unwrap());
        assert!(map_layers.iter().all(|l| !l.name.starts_with("lidar")));
    }
}
