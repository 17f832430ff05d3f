//! The network's architecture as data: an ordered list of layers, each with its type, its
//! parameters and the names of its tensors in the checkpoint's safetensors file.
//!
//! The same list is written into every checkpoint's metadata and printed by
//! `pushgen-trainer bench --json`; `trainer/python/pushgen_model.py` rebuilds the network in
//! PyTorch from it, so the list (not the Rust code) is the definition of the model.
//!
//! The paper's CNN is [`ArchConfig::build`]: four blocks of `conv2d` (stride 1, "same" padding)
//! -> `relu` -> `avg_pool2d` (2 x 2), then `flatten` -> `linear` -> `relu` -> `linear` to
//! the 2-D push vector.
//!
//! The width of the last layer names the [`Head`], how the output is read:
//! - [`OUTPUT_DIM`] (2): [`Head::Regression`], the push displacement (normalised);
//! - [`CLASSIFICATION_OUTPUT_DIM`] (10): [`Head::Classification`], eight logits in
//!   `PushAction::ALL` order, then the perpendicular push's direction (normalised like a
//!   push).

pub use pushgen_proto::Head;
use serde::{Deserialize, Serialize};

/// Side of the square observation image, pixels.
pub const IMAGE_SIDE: i64 = pushgen_sim::camera::OBSERVATION_SIDE as i64;
/// Channels of the observation image (x and y relative to the fingertip).
pub const IMAGE_CHANNELS: i64 = 2;
/// Dimension of the regression head's output (the push displacement's x and y).
pub const OUTPUT_DIM: i64 = 2;
/// Push actions, the classification head's logits.
pub const ACTION_LOGITS: i64 = pushgen_sim::PushAction::ALL.len() as i64;
/// Dimension of the classification head's output: the logits, then a 2-D direction.
pub const CLASSIFICATION_OUTPUT_DIM: i64 = ACTION_LOGITS + OUTPUT_DIM;

/// The width of `head`'s output.
pub fn head_output_dim(head: Head) -> i64 {
    match head {
        Head::Regression => OUTPUT_DIM,
        Head::Classification => CLASSIFICATION_OUTPUT_DIM,
    }
}

/// Why an architecture is not usable.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ArchError {
    /// A layer's parameters do not fit its input.
    #[error("layer {index} ({kind}): {reason}")]
    Layer {
        /// Position in the layer list.
        index: usize,
        /// Layer type.
        kind: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The output is not a vector of [`OUTPUT_DIM`] or [`CLASSIFICATION_OUTPUT_DIM`] values.
    #[error(
        "the network's output has shape {0:?}, not [{OUTPUT_DIM}] (regression) or \
         [{CLASSIFICATION_OUTPUT_DIM}] (classification)"
    )]
    Output(Vec<i64>),
    /// The same tensor name is used twice.
    #[error("tensor name {0} is used by two layers")]
    DuplicateName(String),
}

/// One layer of the network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Layer {
    /// 2-D convolution with bias (`torch.nn.Conv2d`, dilation 1, groups 1, zero padding).
    Conv2d {
        /// Input channels.
        in_channels: i64,
        /// Output channels.
        out_channels: i64,
        /// Square kernel side.
        kernel_size: i64,
        /// Stride.
        stride: i64,
        /// Zero padding on each side.
        padding: i64,
        /// Weight tensor name, shape [out, in, k, k].
        weight: String,
        /// Bias tensor name, shape [out].
        bias: String,
    },
    /// Average pooling (`torch.nn.AvgPool2d`, no padding, floor mode).
    AvgPool2d {
        /// Square window side.
        kernel_size: i64,
        /// Stride.
        stride: i64,
    },
    /// Rectified linear unit.
    Relu,
    /// Flattens every dimension after the batch dimension (`torch.nn.Flatten()`).
    Flatten,
    /// Fully connected layer with bias (`torch.nn.Linear`).
    Linear {
        /// Input features.
        in_features: i64,
        /// Output features.
        out_features: i64,
        /// Weight tensor name, shape [out, in].
        weight: String,
        /// Bias tensor name, shape [out].
        bias: String,
    },
}

impl Layer {
    /// The layer's type as written in the metadata.
    pub fn kind(&self) -> &'static str {
        match self {
            Layer::Conv2d { .. } => "conv2d",
            Layer::AvgPool2d { .. } => "avg_pool2d",
            Layer::Relu => "relu",
            Layer::Flatten => "flatten",
            Layer::Linear { .. } => "linear",
        }
    }

    /// The layer's parameter tensors: (name, shape).
    pub fn tensors(&self) -> Vec<(String, Vec<i64>)> {
        match self {
            Layer::Conv2d {
                in_channels,
                out_channels,
                kernel_size,
                weight,
                bias,
                ..
            } => vec![
                (
                    weight.clone(),
                    vec![*out_channels, *in_channels, *kernel_size, *kernel_size],
                ),
                (bias.clone(), vec![*out_channels]),
            ],
            Layer::Linear {
                in_features,
                out_features,
                weight,
                bias,
            } => vec![
                (weight.clone(), vec![*out_features, *in_features]),
                (bias.clone(), vec![*out_features]),
            ],
            _ => Vec::new(),
        }
    }
}

/// An ordered list of layers mapping a [2, 100, 100] image to a head's output vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Architecture {
    /// The layers, input first.
    pub layers: Vec<Layer>,
}

impl Architecture {
    /// Checks every layer against the shape of its input and returns the shape after each
    /// layer (without the batch dimension).
    pub fn shapes(&self) -> Result<Vec<Vec<i64>>, ArchError> {
        let mut shape = vec![IMAGE_CHANNELS, IMAGE_SIDE, IMAGE_SIDE];
        let mut out = Vec::with_capacity(self.layers.len());
        let mut names = std::collections::HashSet::new();
        for (index, layer) in self.layers.iter().enumerate() {
            let err = |reason: String| ArchError::Layer {
                index,
                kind: layer.kind(),
                reason,
            };
            for (name, _) in layer.tensors() {
                if !names.insert(name.clone()) {
                    return Err(ArchError::DuplicateName(name));
                }
            }
            shape = match layer {
                Layer::Conv2d {
                    in_channels,
                    out_channels,
                    kernel_size,
                    stride,
                    padding,
                    ..
                } => {
                    let [c, h, w] = shape[..] else {
                        return Err(err(format!("needs a [C, H, W] input, got {shape:?}")));
                    };
                    if c != *in_channels {
                        return Err(err(format!("input has {c} channels, not {in_channels}")));
                    }
                    if *out_channels < 1 || *kernel_size < 1 || *stride < 1 || *padding < 0 {
                        return Err(err("channels, kernel and stride must be positive".into()));
                    }
                    // Checked: the numbers come from a checkpoint's metadata, and a kernel larger
                    // than the padded input gives no output (not the 1 that truncating a
                    // negative quotient would).
                    let o = |x: i64| {
                        let span = padding
                            .checked_mul(2)
                            .and_then(|p| p.checked_add(x))
                            .and_then(|x| x.checked_sub(*kernel_size))
                            .filter(|span| *span >= 0)?;
                        Some(span / stride + 1)
                    };
                    let (Some(oh), Some(ow)) = (o(h), o(w)) else {
                        return Err(err(format!(
                            "kernel {kernel_size} with padding {padding} does not fit input {h}x{w}"
                        )));
                    };
                    vec![*out_channels, oh, ow]
                }
                Layer::AvgPool2d {
                    kernel_size,
                    stride,
                } => {
                    let [c, h, w] = shape[..] else {
                        return Err(err(format!("needs a [C, H, W] input, got {shape:?}")));
                    };
                    if *kernel_size < 1 || *stride < 1 || *kernel_size > h || *kernel_size > w {
                        return Err(err(format!("window {kernel_size} does not fit {h}x{w}")));
                    }
                    let o = |x: i64| (x - kernel_size) / stride + 1;
                    vec![c, o(h), o(w)]
                }
                Layer::Relu => shape,
                Layer::Flatten => {
                    let n = shape.iter().try_fold(1i64, |n, d| n.checked_mul(*d));
                    vec![n.ok_or_else(|| err(format!("{shape:?} has more than 2^63 values")))?]
                }
                Layer::Linear {
                    in_features,
                    out_features,
                    ..
                } => {
                    if shape != [*in_features] {
                        return Err(err(format!(
                            "input has shape {shape:?}, not [{in_features}]"
                        )));
                    }
                    if *out_features < 1 {
                        return Err(err("out_features must be positive".into()));
                    }
                    vec![*out_features]
                }
            };
            out.push(shape.clone());
        }
        if shape != [OUTPUT_DIM] && shape != [CLASSIFICATION_OUTPUT_DIM] {
            return Err(ArchError::Output(shape));
        }
        Ok(out)
    }

    /// The head its output width names.
    pub fn head(&self) -> Result<Head, ArchError> {
        let shapes = self.shapes()?;
        let out = shapes.last().map_or(&[][..], |s| &s[..]);
        Ok(if out == [CLASSIFICATION_OUTPUT_DIM] {
            Head::Classification
        } else {
            Head::Regression
        })
    }

    /// Every parameter tensor, in layer order: (name, shape).
    pub fn tensors(&self) -> Vec<(String, Vec<i64>)> {
        self.layers.iter().flat_map(Layer::tensors).collect()
    }

    /// Number of trainable parameters.
    pub fn parameter_count(&self) -> i64 {
        self.tensors()
            .iter()
            .map(|(_, s)| s.iter().product::<i64>())
            .sum()
    }

    /// Multiply-accumulate operations of one forward pass of one image.
    pub fn macs(&self) -> Result<i64, ArchError> {
        let shapes = self.shapes()?;
        Ok(self
            .layers
            .iter()
            .zip(&shapes)
            .map(|(layer, out)| match layer {
                Layer::Conv2d {
                    in_channels,
                    kernel_size,
                    ..
                } => out.iter().product::<i64>() * in_channels * kernel_size * kernel_size,
                Layer::Linear {
                    in_features,
                    out_features,
                    ..
                } => in_features * out_features,
                _ => 0,
            })
            .sum())
    }
}

/// The knobs of the paper's CNN (4 x conv/relu/avg-pool, 2 fully connected layers).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ArchConfig {
    /// Output channels of the four convolutions.
    pub channels: [i64; 4],
    /// Kernel sides of the four convolutions (odd: "same" padding of `k / 2`).
    pub kernels: [i64; 4],
    /// Width of the hidden fully connected layer.
    pub hidden: i64,
}

impl Default for ArchConfig {
    /// The configuration chosen by measurement (see BENCHMARKS.md, "Choosing the CNN").
    fn default() -> Self {
        Self {
            channels: [16, 32, 32, 64],
            kernels: [5, 3, 3, 3],
            hidden: 128,
        }
    }
}

impl ArchConfig {
    /// Parses `C1,C2,C3,C4/K1,K2,K3,K4/H`, e.g. `16,32,32,64/5,3,3,3/128`.
    pub fn parse(text: &str) -> Result<Self, String> {
        let parts: Vec<&str> = text.split('/').collect();
        let bad = || format!("architecture {text:?} is not C1,C2,C3,C4/K1,K2,K3,K4/HIDDEN");
        let [c, k, h] = parts[..] else {
            return Err(bad());
        };
        let four = |s: &str| -> Result<[i64; 4], String> {
            let v: Vec<i64> = s
                .split(',')
                .map(|x| x.trim().parse::<i64>())
                .collect::<Result<_, _>>()
                .map_err(|_| bad())?;
            v.try_into().map_err(|_| bad())
        };
        Ok(Self {
            channels: four(c)?,
            kernels: four(k)?,
            hidden: h.trim().parse().map_err(|_| bad())?,
        })
    }

    /// The `C1,C2,C3,C4/K1,K2,K3,K4/HIDDEN` form that [`ArchConfig::parse`] reads.
    pub fn label(&self) -> String {
        let j = |a: &[i64; 4]| a.map(|x| x.to_string()).join(",");
        format!("{}/{}/{}", j(&self.channels), j(&self.kernels), self.hidden)
    }

    /// The paper's layer list, with the regression head: see [`ArchConfig::build_for`].
    pub fn build(&self) -> Result<Architecture, ArchError> {
        self.build_for(Head::Regression)
    }

    /// The layer list: `conv{i}` -> relu -> 2x2 average pooling for i = 1..4, then flatten,
    /// `fc1` -> relu -> `fc2` with `head`'s output width.
    pub fn build_for(&self, head: Head) -> Result<Architecture, ArchError> {
        let mut layers = Vec::new();
        let mut c_in = IMAGE_CHANNELS;
        let mut side = IMAGE_SIDE;
        for (i, (&c, &k)) in self.channels.iter().zip(&self.kernels).enumerate() {
            if k % 2 == 0 {
                return Err(ArchError::Layer {
                    index: layers.len(),
                    kind: "conv2d",
                    reason: format!("kernel {k} is even: 'same' padding needs an odd kernel"),
                });
            }
            let name = format!("conv{}", i + 1);
            layers.push(Layer::Conv2d {
                in_channels: c_in,
                out_channels: c,
                kernel_size: k,
                stride: 1,
                padding: k / 2,
                weight: format!("{name}.weight"),
                bias: format!("{name}.bias"),
            });
            layers.push(Layer::Relu);
            layers.push(Layer::AvgPool2d {
                kernel_size: 2,
                stride: 2,
            });
            c_in = c;
            side /= 2;
        }
        let flat = c_in * side * side;
        layers.push(Layer::Flatten);
        layers.push(Layer::Linear {
            in_features: flat,
            out_features: self.hidden,
            weight: "fc1.weight".into(),
            bias: "fc1.bias".into(),
        });
        layers.push(Layer::Relu);
        layers.push(Layer::Linear {
            in_features: self.hidden,
            out_features: head_output_dim(head),
            weight: "fc2.weight".into(),
            bias: "fc2.bias".into(),
        });
        let arch = Architecture { layers };
        arch.shapes()?;
        Ok(arch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_cnn_has_four_conv_pool_blocks_and_two_linear_layers() {
        let arch = ArchConfig::default().build().unwrap();
        let kinds: Vec<&str> = arch.layers.iter().map(Layer::kind).collect();
        assert_eq!(kinds.iter().filter(|k| **k == "conv2d").count(), 4);
        assert_eq!(kinds.iter().filter(|k| **k == "avg_pool2d").count(), 4);
        assert_eq!(kinds.iter().filter(|k| **k == "linear").count(), 2);
        let shapes = arch.shapes().unwrap();
        // 100 -> 50 -> 25 -> 12 -> 6.
        assert_eq!(shapes[11], vec![64, 6, 6]);
        assert_eq!(shapes.last().unwrap(), &vec![2]);
        assert_eq!(arch.head().unwrap(), Head::Regression);
        let classify = ArchConfig::default()
            .build_for(Head::Classification)
            .unwrap();
        assert_eq!(classify.shapes().unwrap().last().unwrap(), &vec![10]);
        assert_eq!(classify.head().unwrap(), Head::Classification);
        // Only the last layer differs.
        assert_eq!(classify.layers[..15], arch.layers[..15]);
    }

    #[test]
    fn json_round_trip_and_layer_tags() {
        let arch = ArchConfig::default().build().unwrap();
        let text = serde_json::to_string(&arch).unwrap();
        assert!(
            text.starts_with(r#"[{"type":"conv2d","in_channels":2"#),
            "{text}"
        );
        let back: Architecture = serde_json::from_str(&text).unwrap();
        assert_eq!(back, arch);
    }

    #[test]
    fn mismatched_layers_are_refused() {
        let mut arch = ArchConfig::default().build().unwrap();
        if let Layer::Linear { in_features, .. } = &mut arch.layers[13] {
            *in_features += 1;
        } else {
            panic!("layer 13 should be fc1");
        }
        let e = arch.shapes().unwrap_err();
        assert!(matches!(e, ArchError::Layer { index: 13, .. }), "{e}");
        let even = ArchConfig {
            kernels: [4, 3, 3, 3],
            ..ArchConfig::default()
        };
        assert!(even.build().is_err());
    }

    #[test]
    fn parse_and_label_round_trip() {
        let c = ArchConfig::parse("8,16,32,32/3,3,3,3/64").unwrap();
        assert_eq!(c.channels, [8, 16, 32, 32]);
        assert_eq!(ArchConfig::parse(&c.label()).unwrap(), c);
        assert!(ArchConfig::parse("8,16/3,3,3,3/64").is_err());
    }

    /// Regressions found by fuzzing checkpoints (`fuzz_checkpoint`): layer sizes come from a
    /// checkpoint's metadata, so their arithmetic must not overflow (a panic) and a kernel
    /// larger than its padded input must not be taken for one output.
    #[test]
    fn layer_sizes_from_a_checkpoint_are_checked_without_overflow() {
        let conv = |out_channels, kernel_size, stride, padding| Architecture {
            layers: vec![
                Layer::Conv2d {
                    in_channels: 2,
                    out_channels,
                    kernel_size,
                    stride,
                    padding,
                    weight: "w".into(),
                    bias: "b".into(),
                },
                Layer::Flatten,
            ],
        };
        for (arch, index) in [
            (conv(1, 3, 1, i64::MAX), 0),
            (conv(1, 1, 1, i64::MAX / 2), 0),
            (conv(1, 101, 2, 0), 0),
            (conv(i64::MAX, 1, 1, 0), 1),
        ] {
            let e = arch.shapes().unwrap_err();
            assert!(
                matches!(e, ArchError::Layer { index: i, .. } if i == index),
                "{e}"
            );
        }
        // A kernel as large as the padded input gives one output.
        let fits = conv(1, 102, 1, 1).shapes().unwrap_err();
        assert_eq!(fits, ArchError::Output(vec![1]));
    }
}
