//! Adam exactly as `torch.optim.Adam` (no weight decay, no amsgrad) over any burn module, with
//! its moments kept per parameter in visit order so that they can be saved and resumed.

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{Gradients, Tensor};
use serde::{Deserialize, Serialize};

use airloc_model::nn::{tensor_from, to_vec};
use airloc_model::state::{Entry, StateDict};

use crate::{Result, TrainError};

/// Adam's settings; the release's are lr 1e-4, betas (0.9, 0.999), eps 1e-8.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamSettings {
    /// The learning rate.
    pub lr: f64,
    /// The first moment's decay.
    pub beta1: f64,
    /// The second moment's decay.
    pub beta2: f64,
    /// Added to the second moment's root, against division by zero.
    pub eps: f64,
}

impl Default for AdamSettings {
    fn default() -> Self {
        AdamSettings {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// The optimiser: its settings, the step count and the moments of each parameter.
#[derive(Debug, Clone)]
pub struct Adam {
    pub(crate) settings: AdamSettings,
    /// Steps taken (what the bias corrections use).
    pub step: u64,
    /// Per parameter in visit order: first and second moments, flattened.
    moments: Vec<Option<(Tensor<1>, Tensor<1>)>>,
    /// Per-element step scales of some parameters (index in visit order, `[n]` scales): Adam
    /// on raw inputs with the first layer's rows scaled by `1/σ` steps as Adam on standardised
    /// inputs would.
    pub(crate) scales: Vec<(usize, Tensor<1>)>,
}

struct StepMapper<'a> {
    grads: &'a Gradients,
    adam: &'a mut Adam,
    index: usize,
}

impl ModuleMapper for StepMapper<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let i = self.index;
        self.index += 1;
        let Some(grad) = tensor.grad(self.grads) else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let shape = tensor.dims();
        let n: usize = shape.iter().product();
        let s = self.adam.settings;
        let t = self.adam.step as i32;
        let g = grad.reshape([n]);
        if self.adam.moments.len() <= i {
            self.adam.moments.resize(i + 1, None);
        }
        let (m, v) = match self.adam.moments[i].take() {
            Some((m, v)) => (
                m.mul_scalar(s.beta1) + g.clone().mul_scalar(1.0 - s.beta1),
                v.mul_scalar(s.beta2) + g.clone().square().mul_scalar(1.0 - s.beta2),
            ),
            None => (
                g.clone().mul_scalar(1.0 - s.beta1),
                g.square().mul_scalar(1.0 - s.beta2),
            ),
        };
        // torch: denom = sqrt(v) / sqrt(1 - b2^t) + eps; p -= lr / (1 - b1^t) * m / denom.
        let bc1 = 1.0 - s.beta1.powi(t);
        let bc2_sqrt = (1.0 - s.beta2.powi(t)).sqrt();
        let denom = v.clone().sqrt().div_scalar(bc2_sqrt).add_scalar(s.eps);
        let mut delta = (m.clone() / denom).mul_scalar(s.lr / bc1);
        if let Some((_, scale)) = self.adam.scales.iter().find(|(p, _)| *p == i) {
            delta = delta * scale.clone();
        }
        let updated = tensor.inner() - delta.reshape(shape);
        self.adam.moments[i] = Some((m, v));
        Param::from_mapped_value(id, Tensor::from_inner(updated).require_grad(), mapper)
    }
}

/// Replaces each float parameter by its gradient (zeros where it has none).
struct GradMapper<'a> {
    grads: &'a Gradients,
}

impl ModuleMapper for GradMapper<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let g = tensor
            .grad(self.grads)
            .unwrap_or_else(|| tensor.clone().inner().zeros_like());
        Param::from_mapped_value(id, g, mapper)
    }
}

/// The module with every parameter replaced by its gradient (so that `to_state` names them).
pub fn gradients_of<M: Module>(module: M, grads: &Gradients) -> M {
    module.map(&mut GradMapper { grads })
}

impl Adam {
    /// A fresh optimiser: no steps, no moments.
    pub fn new(settings: AdamSettings) -> Adam {
        Adam {
            settings,
            step: 0,
            moments: Vec::new(),
            scales: Vec::new(),
        }
    }

    /// One step on `module` (on an autodiff device) with the gradients of its loss.
    pub fn step<M: Module>(&mut self, module: M, grads: &Gradients) -> M {
        self.step += 1;
        module.map(&mut StepMapper {
            grads,
            adam: self,
            index: 0,
        })
    }

    /// The moments on the host, per parameter in visit order (`None` before its first step).
    pub(crate) fn host_moments(&self) -> Vec<Option<(Vec<f32>, Vec<f32>)>> {
        self.moments
            .iter()
            .map(|mv| {
                mv.as_ref()
                    .map(|(m, v)| (to_vec(m.clone()), to_vec(v.clone())))
            })
            .collect()
    }

    /// Replace the moments by host values (as [`Adam::host_moments`] gives them), on `device`.
    pub(crate) fn set_host_moments(
        &mut self,
        moments: &[Option<(Vec<f32>, Vec<f32>)>],
        device: &burn::tensor::Device,
    ) {
        self.moments = moments
            .iter()
            .map(|mv| {
                mv.as_ref().map(|(m, v)| {
                    (
                        tensor_from(m.clone(), [m.len()], device),
                        tensor_from(v.clone(), [v.len()], device),
                    )
                })
            })
            .collect();
    }

    /// The moments as `adam.m.<i>` / `adam.v.<i>` entries.
    pub(crate) fn to_state(&self, state: &mut StateDict) {
        for (i, mv) in self.moments.iter().enumerate() {
            if let Some((m, v)) = mv {
                for (name, t) in [("m", m), ("v", v)] {
                    let data = to_vec(t.clone());
                    state.tensors.insert(
                        format!("adam.{name}.{i}"),
                        Entry {
                            shape: vec![data.len()],
                            data,
                        },
                    );
                }
            }
        }
    }

    /// Read the moments written by [`Adam::to_state`] (on `device`), checking their sizes
    /// against `sizes`, the parameter sizes of the module in visit order.
    pub(crate) fn load_moments(
        &mut self,
        state: &StateDict,
        sizes: &[usize],
        device: &burn::tensor::Device,
    ) -> Result<()> {
        self.moments = vec![None; sizes.len()];
        for (i, &n) in sizes.iter().enumerate() {
            let get = |name: &str| state.tensors.get(&format!("adam.{name}.{i}"));
            match (get("m"), get("v")) {
                (Some(m), Some(v)) => {
                    if m.data.len() != n || v.data.len() != n {
                        return Err(TrainError::Resume(format!(
                            "{}: optimiser moments of parameter {i} hold {} values, the model's parameter {n}: the checkpoint is of another configuration",
                            state.source.display(),
                            m.data.len()
                        )));
                    }
                    self.moments[i] = Some((
                        tensor_from(m.data.clone(), [n], device),
                        tensor_from(v.data.clone(), [n], device),
                    ));
                }
                (None, None) => {}
                _ => {
                    return Err(TrainError::Resume(format!(
                        "{}: optimiser moments of parameter {i} are incomplete",
                        state.source.display()
                    )));
                }
            }
        }
        Ok(())
    }
}

/// Number of values of each float parameter, in visit order.
pub(crate) fn parameter_sizes<M: Module>(module: &M) -> Vec<usize> {
    struct Sizes(Vec<usize>);
    impl burn::module::ModuleVisitor for Sizes {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.push(param.val().dims().iter().product());
        }
    }
    let mut v = Sizes(Vec::new());
    module.visit(&mut v);
    v.0
}
