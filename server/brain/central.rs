//! The centralized baseline: a CNN that sees the whole map at once (the paper's "VGG-19 with
//! the entire image"), trained from scratch on the map downsampled to `width × height`.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::relu;

#[derive(Config, Debug)]
pub struct CentralCnnConfig {
    pub channels: usize,
    /// Input size the map is area-averaged to.
    pub width: usize,
    pub height: usize,
    pub classes: usize,
}

#[derive(Module, Debug)]
pub struct CentralCnn {
    pub convs: Vec<Conv2d>,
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
            pool: MaxPool2dConfig::new([2, 2]).with_strides([2, 2]).init(),
            fc1: LinearConfig::new(flat, 128).init(device),
            fc2: LinearConfig::new(128, self.classes).init(device),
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
        self.fc2.forward(relu(self.fc1.forward(x)))
    }
}
