//! PADG: the policy-aware diffusion generator of DIVER, shared by the planner (inference) and
//! the learner (matching loss, GRPO log-prob recomputation), so both run the same network.
//!
//! # Interface
//! - [`PadgConfig`] every size, M, T, normalisation and diffusion constant; [`SamplerConfig`]
//!   truncation step, steps, η, std floor. Both `Default` + serde.
//! - [`SceneInputs`] one scene as plain `Vec`s + shapes (layout of the `scene` topic, no bus);
//!   [`SceneBatch::from_inputs`] batches B of them with each scene's [`Anchors`].
//! - [`Padg::new`] over a `VarBuilder` of a `VarMap`; [`Padg::init_seeded`] re-inits all vars.
//! - [`Padg::encode_scene`] → [`SceneContext`] once per frame; [`Padg::denoise`] one
//!   x0-prediction `(x̂0 [B,M,T,2] normalised, scores [B,M])`.
//! - [`Padg::sample`] → [`Rollout`] (modes in metres, scores, chain `[S+1,B,M,T,2]`, log-probs
//!   `[S,B,M]`, timesteps); [`Padg::chain_log_prob`] recomputes `[S,B,M]` differentiably.
//! - [`Padg::matching_outputs`] → [`MatchingOutputs`] for the matching loss.
//! - [`weights_to_safetensors`], [`load_weights_from_safetensors`] (validates names, shapes,
//!   finiteness), [`apply_weights`], [`save_checkpoint`], [`load_checkpoint`].
//! - [`train_anchors`] k-means anchors (`diver train anchors`), [`Anchors::default_fan`].
//!
//! Training code must avoid candle's fused softmax / layer-norm (no backward, docs/ARCHITECTURE.md §4): this
//! crate uses `candle_nn::ops::softmax` and its own [`nn::LayerNorm`] throughout.

pub mod anchors;
pub mod bus_frames;
pub mod config;
pub mod decoder;
pub mod error;
pub mod image_encoder;
pub mod model;
pub mod nn;
pub mod sampler;
pub mod sampler_info;
pub mod scene;
pub mod scene_encoders;
pub mod schedule;
pub mod synthetic;
pub mod training;
pub mod traj_encoder;
pub mod traj_pooler;
pub mod weights;

pub use anchors::{Anchors, kmeans, train_anchors};
pub use bus_frames::{scene_frame, scene_inputs_from_frame};
pub use config::{DiffusionConfig, PadgConfig, SamplerConfig, TrajNorm};
pub use error::{PadgError, Result};
pub use model::{Padg, SceneContext};
pub use sampler::Rollout;
pub use scene::{HostTensor, SceneBatch, SceneInputs};
pub use schedule::DdimSchedule;
pub use training::MatchingOutputs;
pub use weights::{
    apply_weights, config_for_weights, load_checkpoint, load_weights_from_safetensors,
    read_checkpoint, save_checkpoint, weights_to_safetensors, weights_to_safetensors_with,
};

/// Builds a PADG over a fresh VarMap and initialises it from `seed`.
pub fn build_seeded(
    cfg: &PadgConfig,
    seed: u64,
    device: &candle_core::Device,
) -> Result<(candle_nn::VarMap, Padg)> {
    let varmap = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32, device);
    let model = Padg::new(cfg, vb)?;
    Padg::init_seeded(&varmap, seed)?;
    Ok((varmap, model))
}
