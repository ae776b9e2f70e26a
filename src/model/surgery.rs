//! Network surgery: changes to a trained [`EmbeddingNet`] that leave its function as it
//! was and give training new capacity (`add_stage`, `widen`, `revive_dead_channels`, with
//! `channel_maxima` finding the dead channels).

use std::collections::BTreeMap;

use candle_core::{DType, Device, Result, Tensor, Var};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

use super::config::{layers, Layer, ModelConfig};
use super::net::he_normal;
use super::{EmbeddingNet, Input};

/// A layer [`EmbeddingNet::widen`] changed: its `(c_in, c_out)` before and after.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Widened {
    pub layer: String,
    pub before: (usize, usize),
    pub after: (usize, usize),
}

impl EmbeddingNet {
    /// Appends a coarser stage to both backbones (the last stage's widths, half its
    /// resolution): its convolutions initialised from `seed` (He-normal), its parts of the
    /// header zero, so that the network still computes exactly what it did and training
    /// grows the new stage from there (`sdvsearch train --init CKPT --add-stage`).
    /// Returns the new parameters' names.
    pub fn add_stage(&mut self, seed: u64) -> anyhow::Result<Vec<String>> {
        let mut config = self.config.clone();
        let last = |w: &[usize]| *w.last().expect("validated: at least 3 stages");
        config.lidar_widths.push(last(&config.lidar_widths));
        config.map_widths.push(last(&config.map_widths));
        let raster = config.validate()?;
        let layers = layers(&config, &raster);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x57a6e);
        let mut added = Vec::new();
        for l in &layers {
            let (w, b) = (format!("{}.weight", l.name), format!("{}.bias", l.name));
            if self.params.contains_key(&w) {
                continue;
            }
            let weight = if l.name.contains(".header") {
                Var::zeros((l.c_out, l.c_in * l.kernel * l.kernel), DType::F32, &Device::Cpu)?
            } else {
                he_normal(&mut rng, l)?
            };
            self.params.insert(w.clone(), weight);
            self.params.insert(b.clone(), Var::zeros(l.c_out, DType::F32, &Device::Cpu)?);
            added.extend([w, b]);
        }
        self.config = config;
        self.layers = layers;
        Ok(added)
    }

    /// Widens the backbones' stages and the header's hidden layer to `lidar`, `map` and
    /// `header` channels (each at least what it is, the same number of stages), so that
    /// the network still computes exactly what it did (up to float summation order):
    /// every old weight is kept, the old channels read the new ones through zero weights,
    /// and each new channel gets He-normal weights from `seed` (over all of its inputs)
    /// and a zero bias. Nothing reads a new channel yet, but the weights that would read
    /// it get a gradient (its ReLU output is not zero), so training grows it from there
    /// (`sdvsearch train --init CKPT --lidar-widths ...`). Returns the layers that
    /// changed.
    pub fn widen(
        &mut self,
        lidar: &[usize],
        map: &[usize],
        header: usize,
        seed: u64,
    ) -> anyhow::Result<Vec<Widened>> {
        let old = &self.config;
        let narrower =
            |new: &[usize], old: &[usize]| new.len() != old.len() || new.iter().zip(old).any(|(n, o)| n < o);
        if narrower(lidar, &old.lidar_widths) || narrower(map, &old.map_widths) || header < old.header_width {
            anyhow::bail!(
                "cannot widen a network of LiDAR widths {:?}, map widths {:?} and header width {} to {lidar:?}, {map:?} and {header}: \
                 every width must be at least the old one, with the same number of stages",
                old.lidar_widths,
                old.map_widths,
                old.header_width
            );
        }
        let config = ModelConfig {
            lidar_widths: lidar.to_vec(),
            map_widths: map.to_vec(),
            header_width: header,
            ..old.clone()
        };
        let raster = config.validate()?;
        let layers = layers(&config, &raster);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x71de);
        let mut changed = Vec::new();
        for (l, was) in layers.iter().zip(&self.layers) {
            debug_assert_eq!(l.name, was.name, "widening keeps the layers and their order");
            if (l.c_out, l.c_in) == (was.c_out, was.c_in) {
                continue;
            }
            let (k2, old_row) = (l.kernel * l.kernel, was.c_in * l.kernel * l.kernel);
            let row = l.c_in * k2;
            let old_w = self.params[&format!("{}.weight", l.name)].flatten_all()?.to_vec1::<f32>()?;
            let mut w = he_normal(&mut rng, l)?.flatten_all()?.to_vec1::<f32>()?;
            for o in 0..was.c_out {
                w[o * row..o * row + old_row].copy_from_slice(&old_w[o * old_row..(o + 1) * old_row]);
                w[o * row + old_row..(o + 1) * row].iter_mut().for_each(|v| *v = 0.0);
            }
            let mut b = vec![0f32; l.c_out];
            b[..was.c_out].copy_from_slice(&self.params[&format!("{}.bias", l.name)].to_vec1::<f32>()?);
            self.params.insert(format!("{}.weight", l.name), Var::from_vec(w, (l.c_out, row), &Device::Cpu)?);
            self.params.insert(format!("{}.bias", l.name), Var::from_vec(b, l.c_out, &Device::Cpu)?);
            changed.push(Widened {
                layer: l.name.clone(),
                before: (was.c_in, was.c_out),
                after: (l.c_in, l.c_out),
            });
        }
        self.config = config;
        self.layers = layers;
        Ok(changed)
    }

    /// Per stage, the mean over a batch of each channel of the map backbone's part of the
    /// header (`map.header{s}`): what [`EmbeddingNet::drop_map`] folds into the LiDAR
    /// backbone's part. `map` is `(15, B, H_in, W_in)`.
    pub fn map_header_means(&self, map: &Tensor) -> Result<Vec<Vec<f32>>> {
        if !self.config.use_map {
            return Err(candle_core::Error::Msg("this network has no map backbone".into()));
        }
        self.backbone("map", map)?
            .iter()
            .map(|part| {
                let c = part.dim(0)?;
                part.reshape((c, ()))?.mean(1)?.to_vec1::<f32>()
            })
            .collect()
    }

    /// Whether [`EmbeddingNet::drop_map`] can run: the network reads both inputs.
    pub fn check_drop_map(&self) -> anyhow::Result<()> {
        if !self.config.use_map || !self.config.use_lidar {
            anyhow::bail!(
                "--drop-map needs a network that reads both LiDAR and the map; this one reads {}",
                self.config.inputs_name()
            );
        }
        Ok(())
    }

    /// Removes the map backbone, leaving a LiDAR-only network for logs without an HD map
    /// (`sdvsearch train --init CKPT --drop-map`). `means` (per stage, per header channel:
    /// [`EmbeddingNet::map_header_means`] averaged over training frames) is added to the
    /// LiDAR backbone's header biases, so the network starts out computing what it did
    /// on a map that contributes its average everywhere; training adapts it from there.
    /// Returns the number of parameters removed.
    pub fn drop_map(&mut self, means: &[Vec<f32>]) -> anyhow::Result<usize> {
        self.check_drop_map()?;
        let config = ModelConfig { use_map: false, ..self.config.clone() };
        let stages = self.config.stages();
        if means.len() != stages || means.iter().any(|m| m.len() != self.config.header_width) {
            anyhow::bail!(
                "the map's mean header parts have the wrong shape ({} stages of {:?} channels; {stages} of {} expected)",
                means.len(),
                means.iter().map(Vec::len).collect::<Vec<_>>(),
                self.config.header_width
            );
        }
        let raster = config.validate()?;
        for (s, m) in means.iter().enumerate() {
            self.edit(&format!("lidar.header{s}.bias"), |b| b.iter_mut().zip(m).for_each(|(b, m)| *b += m))?;
        }
        let before = self.num_params();
        self.params.retain(|name, _| !name.starts_with("map."));
        self.layers = layers(&config, &raster);
        self.config = config;
        Ok(before - self.num_params())
    }

    /// Per ReLU layer (the backbones' 3x3 convolutions), the largest output of each
    /// channel on this batch: a channel whose largest output is 0 is dead there (its ReLU
    /// never lets anything through, so nothing trains its weights).
    pub fn channel_maxima(
        &self,
        lidar: Option<&Tensor>,
        map: Option<&Tensor>,
    ) -> Result<BTreeMap<String, Vec<f32>>> {
        let mut out = BTreeMap::new();
        for (prefix, x) in self.inputs(lidar, map)? {
            let mut h = x.clone();
            for s in 0..self.config.stages() {
                for part in ["down", "conv"] {
                    let name = format!("{prefix}.stage{s}.{part}");
                    h = self.conv(&name, &h, true)?;
                    let c = h.dim(0)?;
                    out.insert(name, h.reshape((c, ()))?.max(1)?.to_vec1::<f32>()?);
                }
            }
        }
        Ok(out)
    }

    /// [`EmbeddingNet::channel_maxima`] on plain inputs.
    pub fn channel_maxima_of(
        &self,
        lidar: Option<Input>,
        map: Option<Input>,
    ) -> Result<BTreeMap<String, Vec<f32>>> {
        let lidar = lidar.map(Input::into_tensor).transpose()?;
        let map = map.map(Input::into_tensor).transpose()?;
        self.channel_maxima(lidar.as_ref(), map.as_ref())
    }

    /// Re-initialises the dead channels (largest output <= 0 in `maxima`, from
    /// [`EmbeddingNet::channel_maxima`]): each one's weights He-normal from `seed` and
    /// bias 0, and the weights that read it in the layers after it zero, so that the
    /// network computes exactly what it did (a dead channel's output was 0, and nothing
    /// reads the revived one yet) while both sides of it train again. Returns, per layer
    /// with dead channels, how many were revived.
    pub fn revive_dead_channels(
        &mut self,
        maxima: &BTreeMap<String, Vec<f32>>,
        seed: u64,
    ) -> Result<Vec<(String, usize)>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xdead);
        let mut report = Vec::new();
        for (name, max) in maxima {
            let dead: Vec<usize> = (0..max.len()).filter(|&c| max[c] <= 0.0).collect();
            let Some(layer) = self.layers.iter().find(|l| &l.name == name).cloned() else { continue };
            if dead.is_empty() || max.len() != layer.c_out {
                continue;
            }
            let fan_in = layer.c_in * layer.kernel * layer.kernel;
            let normal = Normal::new(0.0, (2.0 / fan_in as f64).sqrt()).expect("positive std");
            self.edit(&format!("{name}.weight"), |w| {
                for &c in &dead {
                    w[c * fan_in..(c + 1) * fan_in]
                        .iter_mut()
                        .for_each(|v| *v = normal.sample(&mut rng) as f32);
                }
            })?;
            self.edit(&format!("{name}.bias"), |b| dead.iter().for_each(|&c| b[c] = 0.0))?;
            for reader in self.readers(name) {
                let k2 = reader.kernel * reader.kernel;
                let row = reader.c_in * k2;
                self.edit(&format!("{}.weight", reader.name), |w| {
                    for o in 0..reader.c_out {
                        for &c in &dead {
                            w[o * row + c * k2..o * row + (c + 1) * k2].iter_mut().for_each(|v| *v = 0.0);
                        }
                    }
                })?;
            }
            report.push((name.clone(), dead.len()));
        }
        Ok(report)
    }

    /// The layers that read layer `name`'s output: a stage's `down` is read by its `conv`,
    /// a stage's `conv` by the next stage's `down` and by its part of the header.
    fn readers(&self, name: &str) -> Vec<Layer> {
        let mut names = Vec::new();
        if let Some((prefix, rest)) = name.split_once(".stage") {
            if let Some((s, part)) = rest.split_once('.') {
                if let Ok(s) = s.parse::<usize>() {
                    if part == "down" {
                        names.push(format!("{prefix}.stage{s}.conv"));
                    } else {
                        names.push(format!("{prefix}.stage{}.down", s + 1));
                        names.push(format!("{prefix}.header{s}"));
                    }
                }
            }
        }
        self.layers.iter().filter(|l| names.contains(&l.name)).cloned().collect()
    }

    /// Rewrites a parameter's values in place (same shape).
    fn edit(&self, param: &str, f: impl FnOnce(&mut [f32])) -> Result<()> {
        let var = &self.params[param];
        let mut values = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        f(&mut values);
        var.set(&Tensor::from_vec(values, var.dims(), var.device())?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::Attribute;
    use crate::model::ops::tests_support::random;

    #[test]
    fn a_dropped_map_leaves_what_a_map_of_constant_parts_gave() {
        let config =
            ModelConfig { lidar_widths: vec![8, 16, 16], map_widths: vec![4, 8, 8], ..ModelConfig::small() };
        let mut net = EmbeddingNet::new(config, &[Attribute::Parked], 5).unwrap();
        // The map backbone's 3x3 layers read nothing (zero weights) and output their
        // biases, not zero, everywhere: its parts of the header are then constant whatever
        // the map, and their means exact.
        let map_layers: Vec<Layer> =
            net.layers.iter().filter(|l| l.name.starts_with("map.")).cloned().collect();
        for (i, l) in map_layers.iter().enumerate() {
            let noise = random(&[l.c_out], 40 + i as u64).to_vec1::<f32>().unwrap();
            net.edit(&format!("{}.bias", l.name), |b| b.copy_from_slice(&noise)).unwrap();
            if l.name.contains(".stage") {
                net.edit(&format!("{}.weight", l.name), |w| w.fill(0.0)).unwrap();
            }
        }
        let r = net.raster.clone();
        let lidar = random(&[r.lidar_channels(), 2, r.input.rows, r.input.cols], 1);
        let map = random(&[15, 2, r.input.rows, r.input.cols], 2);
        let before: Vec<f32> =
            net.embed(Some(&lidar), Some(&map)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let means = net.map_header_means(&map).unwrap();
        assert!(means.iter().flatten().any(|&m| m != 0.0), "the test's map contributes something");
        let params = net.num_params();
        let removed = net.drop_map(&means).unwrap();
        assert_eq!(net.num_params(), params - removed);
        assert!(net.params.keys().all(|n| !n.starts_with("map.")));
        assert_eq!(net.config.inputs_name(), "lidar");
        let after: Vec<f32> =
            net.embed(Some(&lidar), None).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let worst = before.iter().zip(&after).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(worst < 1e-4, "largest difference {worst}");
        assert!(net.drop_map(&means).is_err(), "no map backbone is left to drop");
        assert!(net.map_header_means(&map).is_err());
    }

    #[test]
    fn an_added_stage_starts_out_computing_what_the_network_did() {
        let config =
            ModelConfig { lidar_widths: vec![8, 16, 16], map_widths: vec![4, 8, 8], ..ModelConfig::small() };
        let mut net = EmbeddingNet::new(config, &[Attribute::Parked], 5).unwrap();
        let r = net.raster.clone();
        let lidar = random(&[r.lidar_channels(), 2, r.input.rows, r.input.cols], 1);
        let map = random(&[15, 2, r.input.rows, r.input.cols], 2);
        let before: Vec<f32> =
            net.embed(Some(&lidar), Some(&map)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let macs = net.macs_per_frame();
        let added = net.add_stage(7).unwrap();
        assert_eq!(net.config.stages(), 4);
        assert_eq!(added.len(), 2 * 3 * 2, "down, conv and header part per backbone, weight and bias");
        assert!(net.macs_per_frame() > macs);
        let after: Vec<f32> =
            net.embed(Some(&lidar), Some(&map)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(before, after);
        // The new stage is live: its header part gets a gradient.
        let e = net.embed(Some(&lidar), Some(&map)).unwrap();
        let grads = e.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let g = grads.get(net.params()["lidar.header3.weight"].as_tensor()).unwrap();
        assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
    }

    #[test]
    fn a_widened_network_starts_out_computing_what_it_did() {
        let mut net =
            EmbeddingNet::new(ModelConfig::small(), &[Attribute::Parked, Attribute::Speed], 5).unwrap();
        let r = net.raster.clone();
        let lidar = random(&[r.lidar_channels(), 2, r.input.rows, r.input.cols], 1);
        let map = random(&[15, 2, r.input.rows, r.input.cols], 2);
        let embed = |net: &EmbeddingNet| -> Vec<f32> {
            net.embed(Some(&lidar), Some(&map)).unwrap().flatten_all().unwrap().to_vec1().unwrap()
        };
        let before = embed(&net);
        let (params, macs) = (net.num_params(), net.macs_per_frame());
        let changed = net.widen(&[16, 24, 16, 16], &[4, 8, 8, 8], 32, 3).unwrap();
        let names: Vec<&str> = changed.iter().map(|w| w.layer.as_str()).collect();
        assert!(names.contains(&"lidar.stage0.down") && names.contains(&"lidar.stage2.down"));
        assert!(names.contains(&"map.header0") && names.contains(&"header.embedding"));
        assert!(!names.contains(&"map.stage0.conv") && !names.contains(&"lidar.stage3.conv"));
        assert_eq!(net.config.lidar_widths, vec![16, 24, 16, 16]);
        assert!(net.num_params() > params && net.macs_per_frame() > macs);
        let after = embed(&net);
        assert_eq!(before.len(), after.len());
        for (i, (x, y)) in before.iter().zip(&after).enumerate() {
            assert!((x - y).abs() <= 1e-5 * (1.0 + x.abs()), "element {i}: {x} against {y}");
        }
        // The new channels are live: what reads them gets a gradient.
        let e = net.embed(Some(&lidar), Some(&map)).unwrap();
        let grads = e.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let g: Vec<Vec<f32>> =
            grads.get(net.params()["lidar.stage1.down.weight"].as_tensor()).unwrap().to_vec2().unwrap();
        assert!(g[0][8 * 9..].iter().any(|v| *v != 0.0), "old channel 0 reading the new inputs 8..16");
        let g: Vec<Vec<f32>> =
            grads.get(net.params()["header.embedding.weight"].as_tensor()).unwrap().to_vec2().unwrap();
        assert!(g[0][16..].iter().any(|v| *v != 0.0), "E reading the new hidden channels");
        // Narrowing, or a different number of stages, is refused.
        assert!(net.widen(&[8, 24, 16, 16], &[4, 8, 8, 8], 32, 3).is_err());
        assert!(net.widen(&[16, 24, 16], &[4, 8, 8], 32, 3).is_err());
        assert!(net.widen(&[16, 24, 16, 16], &[4, 8, 8, 8], 16, 3).is_err());
    }

    /// Kills two channels (weights 0, bias -1), then revives them: the network computes
    /// exactly what it did, the channels are alive again and their weights train.
    #[test]
    fn revived_channels_change_nothing_until_they_train() {
        let mut net = EmbeddingNet::new(ModelConfig::small(), &[Attribute::Parked], 5).unwrap();
        let r = net.raster.clone();
        let lidar = random(&[r.lidar_channels(), 2, r.input.rows, r.input.cols], 1);
        let map = random(&[15, 2, r.input.rows, r.input.cols], 2);
        let name = "lidar.stage1.conv";
        let fan_in = 16 * 9;
        net.edit(&format!("{name}.weight"), |w| w[3 * fan_in..5 * fan_in].iter_mut().for_each(|v| *v = 0.0))
            .unwrap();
        net.edit(&format!("{name}.bias"), |b| b[3..5].iter_mut().for_each(|v| *v = -1.0)).unwrap();
        let maxima = net.channel_maxima(Some(&lidar), Some(&map)).unwrap();
        assert_eq!(maxima.len(), 2 * 2 * 4, "two ReLU layers per stage and backbone");
        assert!(maxima[name][3] <= 0.0 && maxima[name][4] <= 0.0 && maxima[name][5] > 0.0);
        let before: Vec<f32> =
            net.embed(Some(&lidar), Some(&map)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let report = net.revive_dead_channels(&maxima, 1).unwrap();
        assert!(report.contains(&(name.to_string(), 2)), "{report:?}");
        let after: Vec<f32> =
            net.embed(Some(&lidar), Some(&map)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(before, after);
        let maxima = net.channel_maxima(Some(&lidar), Some(&map)).unwrap();
        assert!(maxima[name][3] > 0.0 && maxima[name][4] > 0.0);
        // What reads the revived channels trains (the next stage and the header part).
        let e = net.embed(Some(&lidar), Some(&map)).unwrap();
        let grads = e.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        for reader in ["lidar.header1.weight", "lidar.stage2.down.weight"] {
            let g: Vec<f32> =
                grads.get(net.params()[reader].as_tensor()).unwrap().to_vec2::<f32>().unwrap()[0].clone();
            let k2 = if reader.contains("header") { 1 } else { 9 };
            assert!(g[3 * k2..5 * k2].iter().any(|v| *v != 0.0), "{reader}");
        }
    }
}
