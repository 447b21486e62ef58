//! [`ShardSpec`]: which part of a dataset one `opgp eval` process evaluates, from `--shard I/N`
//! or from a Slurm array / Kubernetes indexed Job.

use serde::{Deserialize, Serialize};

use super::EvalError;

/// Shard I of N.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardSpec {
    /// I, 0-based.
    pub index: usize,
    /// N ≥ 1.
    pub count: usize,
}

impl Default for ShardSpec {
    fn default() -> Self {
        Self { index: 0, count: 1 }
    }
}

impl ShardSpec {
    /// Parses `I/N` (0 ≤ I < N).
    pub fn parse(s: &str) -> Result<Self, EvalError> {
        let bad = || EvalError::Config(format!("--shard {s:?}: expected I/N with 0 <= I < N"));
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let index = i.trim().parse().map_err(|_| bad())?;
        let count = n.trim().parse().map_err(|_| bad())?;
        Self::new(index, count).ok_or_else(bad)
    }

    /// I/N when 0 ≤ I < N.
    pub fn new(index: usize, count: usize) -> Option<Self> {
        (count > 0 && index < count).then_some(Self { index, count })
    }

    /// The shard from the environment: a Slurm array (`SLURM_ARRAY_TASK_ID` minus
    /// `SLURM_ARRAY_TASK_MIN`, N from `SLURM_ARRAY_TASK_COUNT` or `num_shards`) or a
    /// Kubernetes indexed Job (`JOB_COMPLETION_INDEX`, N from `num_shards`). `None` when
    /// neither is set. `env` reads a variable (`std::env::var(..).ok()` in the CLI).
    pub fn from_env(
        num_shards: Option<usize>,
        env: impl Fn(&str) -> Option<String>,
    ) -> Result<Option<Self>, EvalError> {
        let num = |var: &str, v: &str| {
            v.trim()
                .parse::<usize>()
                .map_err(|_| EvalError::Config(format!("{var}={v:?} is not a number")))
        };
        if let Some(id) = env("SLURM_ARRAY_TASK_ID") {
            let min = env("SLURM_ARRAY_TASK_MIN")
                .map(|v| num("SLURM_ARRAY_TASK_MIN", &v))
                .transpose()?
                .unwrap_or(0);
            let count = match (num_shards, env("SLURM_ARRAY_TASK_COUNT")) {
                (Some(n), _) => n,
                (None, Some(c)) => num("SLURM_ARRAY_TASK_COUNT", &c)?,
                (None, None) => {
                    return Err(EvalError::Config("SLURM_ARRAY_TASK_ID is set but neither SLURM_ARRAY_TASK_COUNT nor --num-shards".into()));
                }
            };
            let i = num("SLURM_ARRAY_TASK_ID", &id)?.checked_sub(min).ok_or_else(|| {
                EvalError::Config(format!(
                    "SLURM_ARRAY_TASK_ID={id} is below SLURM_ARRAY_TASK_MIN={min}"
                ))
            })?;
            return Self::new(i, count).map(Some).ok_or_else(|| {
                EvalError::Config(format!(
                    "Slurm task {i} (from 0) is not below the shard count {count}"
                ))
            });
        }
        if let Some(id) = env("JOB_COMPLETION_INDEX") {
            let count = num_shards.ok_or_else(|| {
                EvalError::Config("JOB_COMPLETION_INDEX is set: give the number of shards with --num-shards (the Job's completions)".into())
            })?;
            let i = num("JOB_COMPLETION_INDEX", &id)?;
            return Self::new(i, count).map(Some).ok_or_else(|| {
                EvalError::Config(format!(
                    "JOB_COMPLETION_INDEX={i} is not below --num-shards {count}"
                ))
            });
        }
        Ok(None)
    }

    /// `--shard I/N` if given, else the environment, else the whole dataset.
    pub fn resolve(
        arg: Option<&str>,
        num_shards: Option<usize>,
        env: impl Fn(&str) -> Option<String>,
    ) -> Result<Self, EvalError> {
        match arg {
            Some(s) => Self::parse(s),
            None => Ok(Self::from_env(num_shards, env)?.unwrap_or_default()),
        }
    }

    /// Whether stream item `i` belongs to this shard.
    pub fn owns(&self, i: u64) -> bool {
        i % self.count as u64 == self.index as u64
    }

    /// The partial-result file name: `part-IIIII-of-NNNNN.json`.
    pub fn file_name(&self) -> String {
        format!("part-{:05}-of-{:05}.json", self.index, self.count)
    }
}
