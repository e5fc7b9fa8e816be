//! The observation encoders: V (classification features, eq. 2) and G1 (goal features from
//! the view and the robot's position, eq. 3). Small networks trained from scratch — no
//! pretrained VGG-19 can be had offline. Views up to 6×6 go through an MLP; larger views
//! (campus maps, resized to `encoder_size`) through a strided CNN.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;

use super::kernels::dense::linear;
use burn::tensor::activation::relu;

#[derive(Config, Debug)]
pub struct PatchEncoderConfig {
    /// Side of the (resized) view.
    pub size: usize,
    pub channels: usize,
    /// Extra inputs appended after the convolutions (2 for G1's position, 0 for V).
    #[config(default = 0)]
    pub extra: usize,
    pub features: usize,
    #[config(default = 128)]
    pub hidden: usize,
}

/// `features = MLP([conv(view) ; extra])`.
#[derive(Module, Debug)]
pub struct PatchEncoder {
    pub convs: Vec<Conv2d>,
    pub fc1: Linear,
    pub fc2: Linear,
}

impl PatchEncoderConfig {
    fn conv_plan(&self) -> Vec<(usize, usize)> {
        // (out channels, stride) of each conv; none for tiny views
        if self.size <= 6 { vec![] } else { vec![(16, 2), (32, 2)] }
    }

    /// Width of the flattened conv output.
    fn flat(&self) -> usize {
        let mut side = self.size;
        let mut ch = self.channels;
        for (out, stride) in self.conv_plan() {
            side = side.div_ceil(stride);
            ch = out;
        }
        ch * side * side
    }

    pub fn init(&self, device: &Device) -> PatchEncoder {
        let mut convs = Vec::new();
        let mut ch = self.channels;
        for (out, stride) in self.conv_plan() {
            convs.push(
                Conv2dConfig::new([ch, out], [3, 3])
                    .with_stride([stride, stride])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .init(device),
            );
            ch = out;
        }
        PatchEncoder {
            convs,
            fc1: LinearConfig::new(self.flat() + self.extra, self.hidden).init(device),
            fc2: LinearConfig::new(self.hidden, self.features).init(device),
        }
    }
}

impl PatchEncoder {
    /// # Shapes
    /// - view: `[rows, channels, size, size]`
    /// - extra: `[rows, extra]` or `None`
    /// - returns `[rows, features]`
    pub fn forward(&self, view: Tensor<4>, extra: Option<Tensor<2>>) -> Tensor<2> {
        // Conv views (campus, folders) are centred: raw [0, 1] pixels, all positive, kept the
        // team on a long loss plateau at chance (measured: flat for 600 steps at lr 3e-3).
        let mut x = if self.convs.is_empty() { view } else { (view - 0.5) * 2.0 };
        for conv in &self.convs {
            x = relu(super::kernels::dense::conv(conv, x)); // [rows, out, side/2, side/2]
        }
        let x: Tensor<2> = x.flatten(1, 3); // [rows, flat]
        let x = match extra {
            Some(e) => Tensor::cat(vec![x, e], 1), // [rows, flat + extra]
            None => x,
        };
        relu(linear(&self.fc2, relu(linear(&self.fc1, x)))) // [rows, features]
    }
}
