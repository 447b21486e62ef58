//! The trained network as [`Stage1`]: samples → tensors → `Opgp::forward` → probabilities,
//! plans and scores on the host.

use std::path::{Path, PathBuf};

use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor};

use super::EvalError;
use super::stage1::{Stage1, Stage1Output};
use crate::features::Sample;
use crate::model::batching::host_input;
use crate::model::{Opgp, OpgpConfig};
use crate::train::{TrainError, load_run};

/// The bundled model (a run folder, relative to the project root): `assets/configs/small.toml`
/// trained on 3,000 synthetic scenes (its README.md has the commands and the numbers).
pub const BUNDLED_MODEL: &str = "assets/models/small";

/// A trained [`Opgp`] on a burn device.
pub struct NetworkStage1 {
    model: Opgp,
    config: OpgpConfig,
    device: Device,
    run: PathBuf,
}

impl NetworkStage1 {
    /// Loads a run folder written by `opgp train` (its `config.toml` and
    /// `checkpoint/model.bpk`) onto `device`.
    pub fn load(run: &Path, device: Device) -> Result<Self, TrainError> {
        let (model, config) = load_run(run, &device)?;
        Ok(Self { model, config, device, run: run.to_path_buf() })
    }

    /// The network's config.
    pub fn config(&self) -> &OpgpConfig {
        &self.config
    }
}

fn host<const D: usize>(name: &str, t: Tensor<D>) -> Result<Vec<f32>, EvalError> {
    t.into_data().try_to_vec::<f32>().map_err(|e| {
        EvalError::stage1(name.to_string(), format!("reading the network output: {e:?}"))
    })
}

impl Stage1 for NetworkStage1 {
    fn name(&self) -> String {
        self.run.display().to_string()
    }

    fn predict(&self, samples: &[Sample]) -> Result<Stage1Output, EvalError> {
        let refs: Vec<&Sample> = samples.iter().collect();
        let name = self.name();
        let input = host_input(&refs, &self.config.input)
            .and_then(|hi| hi.to_tensors(&self.config, &self.device))
            .map_err(|e| EvalError::stage1(name.clone(), e))?;
        let out = self.model.forward(&input);
        let g = self.config.input.output_grid;
        let flow = match out.flow {
            Some(f) => host(&name, f)?,
            None => Vec::new(),
        };
        Stage1Output::from_flat(
            self.config.plan.modes,
            g,
            g,
            host(&name, sigmoid(out.occupancy))?,
            &host(&name, out.plans)?,
            host(&name, out.scores)?,
        )
        .map(|o| o.with_flow(flow))
    }
}
