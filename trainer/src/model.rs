//! The push network in tch: parameters for an [`Architecture`], the forward pass, and the
//! input/output normalisation fitted on the training data.
//!
//! The network sees normalised images and predicts normalised pushes:
//! `x_n[c] = (x[c] - input_mean[c]) / input_std[c]` for the two channels, and the push is
//! `y = y_n * output_std + output_mean` per component. Training minimises the mean squared
//! error in the normalised output space. [`PushNet::predict`] applies both for callers.
//!
//! With [`Head::Classification`] the network outputs eight action logits and a normalised
//! direction; [`PushNet::predict`] pushes the most likely action's displacement, and for the
//! perpendicular push (the one action whose displacement depends on the cuboid's pose) the
//! direction output, denormalised and scaled to the action's 3 cm.

use crate::arch::{
    ACTION_LOGITS, ArchError, Architecture, Head, IMAGE_CHANNELS, IMAGE_SIDE, Layer, OUTPUT_DIM,
};
use pushgen_sim::PushAction;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// Floats in one observation image.
pub const IMAGE_LEN: usize = (IMAGE_CHANNELS * IMAGE_SIDE * IMAGE_SIDE) as usize;

/// Errors of building, running or loading a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The architecture is inconsistent.
    #[error(transparent)]
    Arch(#[from] ArchError),
    /// libtorch refused an operation.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// A weight tensor is missing or has the wrong shape or dtype.
    #[error("weights: {0}")]
    Weights(String),
    /// The input is not a whole number of images.
    #[error("input: {0}")]
    Input(String),
    /// The normalisation has a non-positive or non-finite scale.
    #[error("normalisation: {0}")]
    Normalisation(String),
}

/// Affine normalisation of the input channels and the output components.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// Mean of each input channel over every pixel of the training images, m.
    pub input_mean: [f64; 2],
    /// Standard deviation of each input channel over every pixel of the training images, m.
    pub input_std: [f64; 2],
    /// Mean of each push component over the training records, m.
    pub output_mean: [f64; 2],
    /// Standard deviation of each push component over the training records, m.
    pub output_std: [f64; 2],
}

impl Normalisation {
    /// The identity (mean 0, standard deviation 1 everywhere).
    pub const IDENTITY: Normalisation = Normalisation {
        input_mean: [0.0; 2],
        input_std: [1.0; 2],
        output_mean: [0.0; 2],
        output_std: [1.0; 2],
    };

    /// Checks that every scale is positive and finite.
    pub fn validate(&self) -> Result<(), ModelError> {
        let all = self
            .input_mean
            .iter()
            .chain(&self.output_mean)
            .all(|v| v.is_finite());
        let scales = self
            .input_std
            .iter()
            .chain(&self.output_std)
            .all(|v| v.is_finite() && *v > 0.0);
        if all && scales {
            Ok(())
        } else {
            Err(ModelError::Normalisation(format!(
                "means must be finite and standard deviations positive: {self:?}"
            )))
        }
    }
}

/// The network: its architecture, its normalisation and its parameter tensors.
#[derive(Debug)]
pub struct PushNet {
    arch: Architecture,
    head: Head,
    norm: Normalisation,
    device: Device,
    /// Parameters in the order of [`Architecture::tensors`].
    params: Vec<(String, Tensor)>,
    input_mean: Tensor,
    input_std: Tensor,
    output_mean: Tensor,
    output_std: Tensor,
}

impl PushNet {
    /// A freshly initialised network, the way PyTorch initialises `Conv2d` and `Linear`
    /// (weights and biases uniform in +-1/sqrt(fan_in)), drawn from a ChaCha8 stream of
    /// `seed` so that it does not depend on libtorch's global generator.
    pub fn new(
        arch: &Architecture,
        norm: Normalisation,
        device: Device,
        seed: u64,
    ) -> Result<Self, ModelError> {
        arch.shapes()?;
        norm.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut params = Vec::new();
        for layer in &arch.layers {
            let fan_in = match layer {
                Layer::Conv2d {
                    in_channels,
                    kernel_size,
                    ..
                } => in_channels * kernel_size * kernel_size,
                Layer::Linear { in_features, .. } => *in_features,
                _ => continue,
            };
            let bound = 1.0 / (fan_in as f32).sqrt();
            for (name, shape) in layer.tensors() {
                let n: i64 = shape.iter().product();
                let values: Vec<f32> = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
                let t = Tensor::from_slice(&values)
                    .reshape(&shape)
                    .to_device(device)
                    .set_requires_grad(true);
                params.push((name, t));
            }
        }
        Self::assemble(arch, norm, device, params)
    }

    /// A network with the given parameters (name -> tensor, any order; copied to `device`).
    pub fn from_tensors(
        arch: &Architecture,
        norm: Normalisation,
        device: Device,
        tensors: Vec<(String, Tensor)>,
    ) -> Result<Self, ModelError> {
        arch.shapes()?;
        norm.validate()?;
        let mut by_name: std::collections::HashMap<String, Tensor> = tensors.into_iter().collect();
        let mut params = Vec::new();
        for (name, shape) in arch.tensors() {
            let t = by_name
                .remove(&name)
                .ok_or_else(|| ModelError::Weights(format!("tensor {name} is missing")))?;
            if t.size() != shape {
                return Err(ModelError::Weights(format!(
                    "tensor {name} has shape {:?}, the architecture says {shape:?}",
                    t.size()
                )));
            }
            if t.kind() != Kind::Float {
                return Err(ModelError::Weights(format!(
                    "tensor {name} is {:?}, not F32",
                    t.kind()
                )));
            }
            let t = t.to_device(device).detach().set_requires_grad(true);
            params.push((name, t));
        }
        Self::assemble(arch, norm, device, params)
    }

    fn assemble(
        arch: &Architecture,
        norm: Normalisation,
        device: Device,
        params: Vec<(String, Tensor)>,
    ) -> Result<Self, ModelError> {
        let f = |v: [f64; 2], shape: &[i64]| {
            Tensor::from_slice(&v.map(|x| x as f32))
                .reshape(shape)
                .to_device(device)
        };
        Ok(Self {
            arch: arch.clone(),
            head: arch.head()?,
            input_mean: f(norm.input_mean, &[1, IMAGE_CHANNELS, 1, 1]),
            input_std: f(norm.input_std, &[1, IMAGE_CHANNELS, 1, 1]),
            output_mean: f(norm.output_mean, &[1, OUTPUT_DIM]),
            output_std: f(norm.output_std, &[1, OUTPUT_DIM]),
            norm,
            device,
            params,
        })
    }

    /// The architecture.
    pub fn architecture(&self) -> &Architecture {
        &self.arch
    }

    /// How its output is read.
    pub fn head(&self) -> Head {
        self.head
    }

    /// The normalisation.
    pub fn normalisation(&self) -> &Normalisation {
        &self.norm
    }

    /// The device the parameters live on.
    pub fn device(&self) -> Device {
        self.device
    }

    /// The parameters in architecture order: (name, tensor). The tensors require gradients.
    pub fn parameters(&self) -> &[(String, Tensor)] {
        &self.params
    }

    /// Normalises a raw [N, 2, 100, 100] image batch.
    pub fn normalise_input(&self, images: &Tensor) -> Tensor {
        (images - &self.input_mean) / &self.input_std
    }

    /// Normalises raw [N, 2] pushes (training targets).
    pub fn normalise_output(&self, pushes: &Tensor) -> Tensor {
        (pushes - &self.output_mean) / &self.output_std
    }

    /// The layers applied to an already normalised [N, 2, 100, 100] batch: the head's output
    /// (normalised pushes, or logits and a normalised direction).
    pub fn forward_normalised(&self, x: &Tensor) -> Tensor {
        let mut x = x.shallow_clone();
        let mut p = self.params.iter().map(|(_, t)| t);
        for layer in &self.arch.layers {
            x = match layer {
                Layer::Conv2d {
                    stride, padding, ..
                } => {
                    let (w, b) = (p.next().unwrap(), p.next().unwrap());
                    x.conv2d(w, Some(b), [*stride; 2], [*padding; 2], [1, 1], 1)
                }
                Layer::AvgPool2d {
                    kernel_size,
                    stride,
                } => x.avg_pool2d([*kernel_size; 2], [*stride; 2], [0, 0], false, true, None),
                Layer::Relu => x.relu(),
                Layer::Flatten => x.flatten(1, -1),
                Layer::Linear { .. } => {
                    let (w, b) = (p.next().unwrap(), p.next().unwrap());
                    x.linear(w, Some(b))
                }
            };
        }
        x
    }

    /// Raw [N, 2, 100, 100] images -> the head's output: normalised [N, 2] pushes (what
    /// training compares with [`PushNet::normalise_output`] of the targets), or [N, 10] logits
    /// and normalised direction.
    pub fn forward(&self, images: &Tensor) -> Tensor {
        self.forward_normalised(&self.normalise_input(images))
    }

    /// Raw images (`n` images, channel-major, [`IMAGE_LEN`] floats each) -> pushes in m.
    pub fn predict(&self, images: &[f32], n: usize) -> Result<Vec<[f32; 2]>, ModelError> {
        if images.len() != n * IMAGE_LEN {
            return Err(ModelError::Input(format!(
                "predict: {} floats is not {n} images of {IMAGE_LEN}",
                images.len()
            )));
        }
        let _guard = tch::no_grad_guard();
        let x = Tensor::from_slice(images)
            .reshape([n as i64, IMAGE_CHANNELS, IMAGE_SIDE, IMAGE_SIDE])
            .to_device(self.device);
        let out = self.forward(&x);
        let push_n = match self.head {
            Head::Regression => out.shallow_clone(),
            Head::Classification => out.narrow(1, ACTION_LOGITS, OUTPUT_DIM),
        };
        let y = (push_n * &self.output_std + &self.output_mean)
            .to_device(Device::Cpu)
            .contiguous();
        let mut flat = vec![0f32; n * 2];
        y.f_copy_data(&mut flat, n * 2)?;
        let mut pushes: Vec<[f32; 2]> = flat.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
        if self.head == Head::Classification {
            let chosen = out
                .narrow(1, 0, ACTION_LOGITS)
                .argmax(1, false)
                .to_device(Device::Cpu);
            let mut actions = vec![0i64; n];
            chosen.f_copy_data(&mut actions, n)?;
            for (push, a) in pushes.iter_mut().zip(actions) {
                *push = action_push(PushAction::ALL[a as usize], *push);
            }
        }
        Ok(pushes)
    }
}

/// The push of `action` chosen by the classification head whose direction output is
/// `direction` (m): a fixed action's own displacement; the perpendicular push along the
/// direction, at the action's length (a zero direction is pushed as it is).
pub fn action_push(action: PushAction, direction: [f32; 2]) -> [f32; 2] {
    if let Some(d) = action.fixed_displacement() {
        return [d.x as f32, d.y as f32];
    }
    let len = (direction[0] as f64).hypot(direction[1] as f64);
    if len < 1e-9 {
        return direction;
    }
    let scale = action.nominal_length() / len;
    [
        (direction[0] as f64 * scale) as f32,
        (direction[1] as f64 * scale) as f32,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arch::ArchConfig;

    fn small() -> Architecture {
        ArchConfig {
            channels: [4, 4, 8, 8],
            kernels: [3, 3, 3, 3],
            hidden: 16,
        }
        .build()
        .unwrap()
    }

    #[test]
    fn initialisation_is_seeded() {
        let arch = small();
        let a = PushNet::new(&arch, Normalisation::IDENTITY, Device::Cpu, 7).unwrap();
        let b = PushNet::new(&arch, Normalisation::IDENTITY, Device::Cpu, 7).unwrap();
        let c = PushNet::new(&arch, Normalisation::IDENTITY, Device::Cpu, 8).unwrap();
        for ((_, x), ((_, y), (_, z))) in a.params.iter().zip(b.params.iter().zip(&c.params)) {
            assert!(x.equal(y));
            assert!(!x.equal(z));
        }
    }

    #[test]
    fn predict_applies_the_output_normalisation() {
        let arch = small();
        let id = PushNet::new(&arch, Normalisation::IDENTITY, Device::Cpu, 1).unwrap();
        let norm = Normalisation {
            output_mean: [0.5, -0.25],
            output_std: [2.0, 4.0],
            ..Normalisation::IDENTITY
        };
        let tensors = id
            .parameters()
            .iter()
            .map(|(n, t)| (n.clone(), t.detach().copy()))
            .collect();
        let scaled = PushNet::from_tensors(&arch, norm, Device::Cpu, tensors).unwrap();
        let img: Vec<f32> = (0..IMAGE_LEN).map(|i| (i % 7) as f32 * 0.01).collect();
        let a = id.predict(&img, 1).unwrap()[0];
        let b = scaled.predict(&img, 1).unwrap()[0];
        assert!((b[0] - (a[0] * 2.0 + 0.5)).abs() < 1e-5, "{a:?} {b:?}");
        assert!((b[1] - (a[1] * 4.0 - 0.25)).abs() < 1e-5, "{a:?} {b:?}");
    }

    #[test]
    fn the_classification_head_pushes_its_chosen_actions_displacement() {
        let arch = ArchConfig {
            channels: [4, 4, 8, 8],
            kernels: [3, 3, 3, 3],
            hidden: 16,
        }
        .build_for(Head::Classification)
        .unwrap();
        let norm = Normalisation {
            output_mean: [0.001, 0.002],
            output_std: [0.01, 0.01],
            ..Normalisation::IDENTITY
        };
        let img: Vec<f32> = (0..IMAGE_LEN).map(|i| (i % 5) as f32 * 0.01).collect();
        // fc2 ignores its input: the output is its bias, logits then direction.
        let with_bias = |bias: [f32; 10]| {
            let fresh = PushNet::new(&arch, norm, Device::Cpu, 1).unwrap();
            let tensors = fresh
                .parameters()
                .iter()
                .map(|(n, t)| match n.as_str() {
                    "fc2.weight" => (n.clone(), t.detach().zeros_like()),
                    "fc2.bias" => (n.clone(), Tensor::from_slice(&bias)),
                    _ => (n.clone(), t.detach().copy()),
                })
                .collect();
            let net = PushNet::from_tensors(&arch, norm, Device::Cpu, tensors).unwrap();
            assert_eq!(net.head(), Head::Classification);
            net.predict(&img, 1).unwrap()[0]
        };
        for a in PushAction::ALL {
            let mut bias = [0.0f32; 10];
            bias[a.index()] = 3.0;
            // Normalised direction (0.5, 1.0) is (0.006, 0.012) m: pushed at 3 cm.
            bias[8] = 0.5;
            bias[9] = 1.0;
            let push = with_bias(bias);
            match a.fixed_displacement() {
                Some(d) => assert_eq!(push, [d.x as f32, d.y as f32], "{a:?}"),
                None => {
                    let s = 0.03 / 0.006f64.hypot(0.012);
                    assert!((push[0] as f64 - 0.006 * s).abs() < 1e-6, "{push:?}");
                    assert!((push[1] as f64 - 0.012 * s).abs() < 1e-6, "{push:?}");
                }
            }
        }
    }

    #[test]
    fn wrong_weights_are_refused() {
        let arch = small();
        let e =
            PushNet::from_tensors(&arch, Normalisation::IDENTITY, Device::Cpu, vec![]).unwrap_err();
        assert!(e.to_string().contains("conv1.weight is missing"), "{e}");
        let bad = Normalisation {
            input_std: [0.0, 1.0],
            ..Normalisation::IDENTITY
        };
        assert!(PushNet::new(&arch, bad, Device::Cpu, 1).is_err());
    }
}
