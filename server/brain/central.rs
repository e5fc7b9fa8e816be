//! The centralized baseline: a CNN that sees the whole map at once (the paper's "VGG-19 with
//! the entire image"), trained from scratch on the map downsampled to `width × height`, and
//! its inference on sensed maps (what evaluation and training's validation both call).

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{DropoutConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::relu;

use super::argmax;
use crate::world::SensedMap;

#[derive(Config, Debug)]
pub struct CentralCnnConfig {
    pub channels: usize,
    /// Input size the map is area-averaged to.
    pub width: usize,
    pub height: usize,
    pub classes: usize,
    /// Width of the hidden fully connected layer.
    #[config(default = 128)]
    pub hidden: usize,
    /// Dropout on the hidden layer while training (a probability; none at inference).
    #[config(default = 0.0)]
    pub dropout: f64,
}

#[derive(Module, Debug)]
pub struct CentralCnn {
    pub convs: Vec<Conv2d>,
    /// Dropout probability of the hidden layer; a constant, not a weight, so models saved
    /// before it existed load unchanged.
    pub dropout: f64,
    pub pool: MaxPool2d,
    pub fc1: Linear,
    pub fc2: Linear,
}

impl CentralCnnConfig {
    fn widths(&self) -> Vec<usize> {
        if self.width.min(self.height) >= 48 {
            vec![32, 64, 64]
        } else {
            vec![32, 64]
        }
    }

    pub fn init(&self, device: &Device) -> CentralCnn {
        let widths = self.widths();
        let mut ch = self.channels;
        let mut convs = Vec::new();
        for &out in &widths {
            convs.push(
                Conv2dConfig::new([ch, out], [3, 3])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .init(device),
            );
            ch = out;
        }
        let shrink = 1 << widths.len();
        let flat = ch * (self.width / shrink) * (self.height / shrink);
        CentralCnn {
            convs,
            dropout: self.dropout,
            pool: MaxPool2dConfig::new([2, 2]).with_strides([2, 2]).init(),
            fc1: LinearConfig::new(flat, self.hidden).init(device),
            fc2: LinearConfig::new(self.hidden, self.classes).init(device),
        }
    }
}

impl CentralCnn {
    /// # Shapes
    /// `[batch, channels, height, width]` → `[batch, classes]`
    pub fn forward(&self, maps: Tensor<4>) -> Tensor<2> {
        let mut x = maps;
        for conv in &self.convs {
            x = self.pool.forward(relu(conv.forward(x))); // [batch, out, h/2, w/2]
        }
        let x: Tensor<2> = x.flatten(1, 3); // [batch, flat]
        let hidden = relu(self.fc1.forward(x));
        // Dropout acts only on an autodiff device, i.e. while training.
        let hidden = DropoutConfig::new(self.dropout).init().forward(hidden);
        self.fc2.forward(hidden)
    }
}

/// The whole factor a map of width `w` is box-downsampled by for the central CNN: the map
/// itself up to 64 px wide, else at most 64 wide.
pub fn central_scale(w: usize) -> usize {
    w.div_ceil(64).max(1)
}

/// The input size of the central CNN for a `w × h` map.
pub fn central_input(w: usize, h: usize) -> (usize, usize) {
    let f = central_scale(w);
    (w / f, h / f)
}

/// The CNN's input for maps at [`central_scale`], `[maps, channels, height, width]` as a
/// host buffer.
pub fn central_pixels(maps: &[&(SensedMap, usize)], cfg: &CentralCnnConfig) -> Vec<f32> {
    let mut data = Vec::with_capacity(maps.len() * cfg.channels * cfg.width * cfg.height);
    for (map, _) in maps {
        data.extend(map.image.to_chw(cfg.width, cfg.height));
    }
    data
}

/// Class predictions of the central CNN on maps at [`central_scale`].
pub fn central_predict(cnn: &CentralCnn, cfg: &CentralCnnConfig, maps: &[&(SensedMap, usize)], device: &Device) -> Vec<usize> {
    let x = Tensor::from_data(
        TensorData::new(central_pixels(maps, cfg), [maps.len(), cfg.channels, cfg.height, cfg.width]),
        device,
    );
    let logits = cnn.forward(x);
    let v: Vec<f32> = logits.into_data().convert::<f32>().try_to_vec().expect("f32");
    v.chunks(cfg.classes).map(argmax).collect()
}
