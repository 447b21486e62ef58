//! `opgp synth`: a synthetic WOMD scenario generator.
//!
//! Each scenario is built from one of six families ([`Family`]): a map (lane graph with
//! entry/exit lanes, neighbours and boundaries, road lines and edges, crosswalks, stop signs,
//! phased signals), agents placed on it, and a 10 Hz simulation in f64 in which vehicles and
//! cyclists follow lane routes with an intelligent-driver model that respects speed limits,
//! leads, red lights, stop signs and junction right of way, while pedestrians walk sidewalks and
//! cross when clear. The SDC is driven by the same model, so its logged future is a plausible
//! expert plan; some scenes stage an interaction (a braking lead, a cut-in, a pedestrian
//! stepping out, a cyclist swerving into the lane) where a plan that ignores others collides.
//! The log is then "sensed": states beyond sensor range, behind buildings (the `occluded`
//! family) or in random dropouts are invalid.
//!
//! Determinism: scene `i` of seed `s` depends only on `(s, i)` and the config — a
//! [`ChaCha8Rng`] seeded with `s` on stream `i` — so it is the same whatever the number of
//! scenes, the shard split or the thread count. The family of scene `i` is
//! `families[i % families.len()]`, so every family appears once `N ≥ families.len()`.

mod agents;
pub mod check;
pub mod families;
mod geom;
mod junctions;
mod map;
mod output;
mod parking;
mod roads;
mod rules;
mod scene;
pub mod sim;

use std::fs;
use std::io::{BufWriter, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};

use prost::Message;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub use families::Family;
pub use sim::SimConfig;

use crate::womd::proto::Scenario;
use crate::womd::tfrecord::RecordWriter;

/// A generator failure.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// A family name that is not one of the six.
    #[error("unknown scene family `{name}` (known: {known})")]
    UnknownFamily {
        /// The name given.
        name: String,
        /// The valid names.
        known: String,
    },
    /// A config value out of range.
    #[error("invalid synth config: {0}")]
    Config(String),
    /// Writing a shard failed.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Generator settings. The defaults reproduce WOMD's layout (91 steps at 10 Hz, current step
/// 10); the behavioural numbers are this generator's own (there is no paper value for them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthConfig {
    /// Families used round-robin by scene index. Default: all six.
    pub families: Vec<Family>,
    /// Logged steps per scenario (WOMD: 91).
    pub steps: usize,
    /// Index of the current step (WOMD: 10).
    pub current_index: usize,
    /// Probability that a scene stages an interaction with the SDC (default 0.6).
    pub interaction_prob: f64,
    /// States farther than this from the SDC are invalid, m (default 100).
    pub sensor_range: f64,
    /// Probability that a non-SDC track has sensor dropouts (default 0.15).
    pub dropout_prob: f64,
    /// Longest dropout, steps (default 5).
    pub dropout_max: usize,
    /// At most this many `tracks_to_predict` (default 8).
    pub max_predict: usize,
    /// Only agents this close to the SDC at the current step are predicted, m (default 40).
    pub predict_radius: f64,
    /// Simulation constants.
    pub sim: SimConfig,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            families: Family::ALL.to_vec(),
            steps: 91,
            current_index: 10,
            interaction_prob: 0.6,
            sensor_range: 100.0,
            dropout_prob: 0.15,
            dropout_max: 5,
            max_predict: 8,
            predict_radius: 40.0,
            sim: SimConfig::default(),
        }
    }
}

impl SynthConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), SynthError> {
        let bad = |m: &str| Err(SynthError::Config(m.to_string()));
        if self.families.is_empty() {
            return bad("families is empty");
        }
        if self.steps < 2 || self.current_index >= self.steps {
            return bad("need steps >= 2 and current_index < steps");
        }
        if !(0.0..=1.0).contains(&self.interaction_prob)
            || !(0.0..=1.0).contains(&self.dropout_prob)
        {
            return bad("probabilities must lie in [0, 1]");
        }
        if self.sim.dt <= 0.0 || self.sim.max_decel <= 0.0 {
            return bad("sim.dt and sim.max_decel must be positive");
        }
        Ok(())
    }

    /// The family of scene `index` (all six in turn when `families` is empty).
    pub fn family_for(&self, index: u64) -> Family {
        let list: &[Family] = if self.families.is_empty() { &Family::ALL } else { &self.families };
        list[(index % list.len() as u64) as usize]
    }
}

/// The random stream of scene `index` under `seed`.
pub fn scenario_rng(seed: u64, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index);
    rng
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The scenario id of scene `index` under `seed`, of family `family`:
/// `synth-<family>-<16 hex digits>`. The prefix tells synthetic scenes from real WOMD ones
/// (whose ids are 16 hex digits) and names the family, so evaluation can break its tables
/// down by family ([`family_of`]) without knowing how the data was made.
pub fn scenario_id(seed: u64, index: u64, family: Family) -> String {
    let hash = splitmix(splitmix(seed) ^ index.wrapping_mul(0xd6e8_feb8_6659_fd93));
    format!("{SYNTH_ID_PREFIX}{family}-{hash:016x}")
}

/// Prefix of every synthetic scenario id.
pub const SYNTH_ID_PREFIX: &str = "synth-";

/// The family of a synthetic scenario from its id ([`scenario_id`]); `None` for any other id
/// (a real WOMD scenario).
pub fn family_of(scenario_id: &str) -> Option<Family> {
    let rest = scenario_id.strip_prefix(SYNTH_ID_PREFIX)?;
    let (name, hash) = rest.rsplit_once('-')?;
    (hash.len() == 16 && hash.chars().all(|c| c.is_ascii_hexdigit()))
        .then(|| name.parse().ok())
        .flatten()
}

/// Generates scene `index` of `seed`. `config` must have passed [`SynthConfig::validate`].
pub fn generate(config: &SynthConfig, seed: u64, index: u64) -> Scenario {
    let mut rng = scenario_rng(seed, index);
    let family = config.family_for(index);
    let t_current = (config.sim.warmup_steps + config.current_index) as f64 * config.sim.dt;
    let knobs = scene::Knobs { interaction_prob: config.interaction_prob, t_current };
    let scene = families::build(family, &mut rng, knobs);
    let poses = sim::simulate(&scene.map, &scene.specs, &config.sim, config.steps);
    output::assemble(&scene, &poses, &mut rng, config, scenario_id(seed, index, family))
}

/// File name of shard `k` of `n`: `synth-00000-of-00004.tfrecord`.
pub fn shard_name(k: usize, n: usize) -> String {
    format!("synth-{k:05}-of-{n:05}.tfrecord")
}

/// Contiguous scene-index ranges of `shards` shards over `scenes` scenes (sizes differ by at
/// most one).
pub fn shard_ranges(scenes: u64, shards: usize) -> Vec<Range<u64>> {
    let k = shards.max(1) as u64;
    (0..k).map(|i| scenes * i / k..scenes * (i + 1) / k).collect()
}

/// Writes `scenes` scenarios of `seed` into `shards` TFRecord shards in `out` (created if
/// missing). Each shard goes to a hidden temp file first and is renamed into place when
/// complete. Scenes are generated in parallel but written in index order, so the bytes do not
/// depend on the thread count. `progress` is called with the number of scenes just finished.
pub fn write_shards(
    config: &SynthConfig,
    out: &Path,
    scenes: u64,
    seed: u64,
    shards: usize,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<PathBuf>, SynthError> {
    config.validate()?;
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| SynthError::Io { path, source }
    };
    fs::create_dir_all(out).map_err(io(out))?;
    let ranges = shard_ranges(scenes, shards);
    let mut written = Vec::with_capacity(ranges.len());
    for (k, range) in ranges.iter().enumerate() {
        let name = shard_name(k, ranges.len());
        let path = out.join(&name);
        let tmp = out.join(format!(".{name}.tmp"));
        let file = fs::File::create(&tmp).map_err(io(&tmp))?;
        let mut writer = RecordWriter::new(BufWriter::new(file));
        let idx: Vec<u64> = range.clone().collect();
        for chunk in idx.chunks(64) {
            let encoded: Vec<Vec<u8>> =
                chunk.par_iter().map(|&i| generate(config, seed, i).encode_to_vec()).collect();
            for bytes in &encoded {
                writer.write_record(bytes).map_err(io(&tmp))?;
            }
            progress(chunk.len() as u64);
        }
        let mut sink = writer.finish().map_err(io(&tmp))?;
        sink.flush().map_err(io(&tmp))?;
        drop(sink);
        // Readers never see a partial shard: it appears under its name only when complete.
        fs::rename(&tmp, &path).map_err(io(&path))?;
        written.push(path);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_and_ranges() {
        let id = scenario_id(7, 0, Family::TJunction);
        assert!(id.starts_with("synth-t-junction-") && id.len() == 17 + 16, "{id}");
        assert_eq!(family_of(&id), Some(Family::TJunction));
        assert_eq!(family_of("637f20cafde22ff8"), None, "a real WOMD id");
        assert_eq!(family_of("synth-roundabout-0123456789abcdef"), None);
        assert_ne!(scenario_id(7, 0, Family::Fork), scenario_id(7, 1, Family::Fork));
        assert_ne!(scenario_id(7, 0, Family::Fork), scenario_id(8, 0, Family::Fork));
        assert_eq!(shard_ranges(10, 4), vec![0..2, 2..5, 5..7, 7..10]);
        assert_eq!(shard_name(3, 4), "synth-00003-of-00004.tfrecord");
        assert_eq!("T-Junction".parse::<Family>().ok(), Some(Family::TJunction));
        assert!("roundabout".parse::<Family>().is_err());
    }

    #[test]
    fn config_round_trips_through_toml() {
        let cfg = SynthConfig {
            families: vec![Family::TJunction, Family::Parking],
            ..SynthConfig::default()
        };
        let text = toml::to_string(&cfg).unwrap_or_default();
        assert!(text.contains("\"t-junction\""), "{text}");
        assert_eq!(toml::from_str::<SynthConfig>(&text).ok(), Some(cfg));
        let partial: Option<SynthConfig> =
            toml::from_str("sensor_range = 80.0\n[sim]\ngap_time = 4.0\n").ok();
        let partial = partial.unwrap_or_default();
        assert_eq!((partial.sensor_range, partial.sim.gap_time, partial.steps), (80.0, 4.0, 91));
        assert!(toml::from_str::<SynthConfig>("no_such_knob = 1").is_err());
    }
}
