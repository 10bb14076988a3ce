//! PADG, the policy-aware diffusion generator of DIVER (paper §"Policy-Aware Diffusion
//! Generator"): an x0-predicting conditional denoiser of M trajectory modes.
//!
//! Per frame, [`Padg::encode_scene`] builds the conditions once: multi-scale camera features,
//! agent and map memories (projected for every decoder layer) and the ego query. Per denoising
//! step, [`Padg::denoise`] encodes the noisy trajectories and their anchors (`Enc(PE(τ))`), the
//! reference trajectories (`F_ref`), and runs the conditional decoder layers, each refining the
//! trajectory estimate that the next layer's TrajPooler samples the images at.

use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::{PadgConfig, TrajNorm};
use crate::decoder::{DecoderInputs, DecoderLayer, LayerMemories, PlanningHeads, TimeEmbedding};
use crate::image_encoder::{FeatureLevel, ImageEncoder};
use crate::nn::ProjectedMemory;
use crate::scene::SceneBatch;
use crate::scene_encoders::{AgentEncoder, EgoEncoder, MapEncoder};
use crate::traj_encoder::{ReferenceEncoder, TrajectoryEncoder};
use crate::traj_pooler::{Camera, scene_features};

/// The per-frame conditions of the denoiser.
#[derive(Debug, Clone)]
pub struct SceneContext {
    pub batch: usize,
    pub modes: usize,
    /// Ego/navigation token `[B, 1, d]`
    pub ego: Tensor,
    /// Per decoder layer
    pub memories: Vec<LayerMemories>,
    pub levels: Vec<FeatureLevel>,
    /// The levels stacked per scene for the TrajPooler, `[B, rows, d]` (once per frame)
    pub features: Tensor,
    pub cameras: Vec<Camera>,
    pub n_cams: usize,
    /// Normalised anchors of each scene's command `[B, M, T, 2]`
    pub anchors: Tensor,
}

/// Anchors and reference trajectories encoded once and reused across the denoising steps.
#[derive(Debug, Clone)]
pub struct EncodedGuidance {
    /// Per decoder layer, the anchor waypoint tokens projected as keys/values
    anchors: Vec<ProjectedMemory>,
    /// Planning query `Q = ego + F_ref` `[B, M, d]`
    query: Tensor,
}

#[derive(Debug, Clone)]
pub struct Padg {
    cfg: PadgConfig,
    image_encoder: ImageEncoder,
    agent_encoder: AgentEncoder,
    map_encoder: MapEncoder,
    ego_encoder: EgoEncoder,
    traj_encoder: TrajectoryEncoder,
    ref_encoder: ReferenceEncoder,
    time_embedding: TimeEmbedding,
    layers: Vec<DecoderLayer>,
    heads: PlanningHeads,
    /// `[2]` metres per normalised unit (x, y) and centre, for in-graph (de)normalisation
    norm_scale: Tensor,
    norm_center: Tensor,
}

/// `[2]` tensors of the normalisation scale and centre.
fn norm_tensors(norm: &TrajNorm, device: &Device) -> Result<(Tensor, Tensor)> {
    Ok((
        Tensor::new(&[norm.x_scale, norm.y_scale], device)?,
        Tensor::new(&[norm.x_center, norm.y_center], device)?,
    ))
}

impl Padg {
    pub fn new(cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.horizon == 0 || cfg.n_decoder_layers == 0 || cfg.pooler_heights.is_empty() {
            candle_core::bail!("PADG needs horizon, decoder layers and pooler heights > 0");
        }
        let layers = (0..cfg.n_decoder_layers)
            .map(|i| DecoderLayer::new(cfg, vb.pp(format!("decoder{i}"))))
            .collect::<Result<_>>()?;
        let (norm_scale, norm_center) = norm_tensors(&cfg.norm, vb.device())?;
        Ok(Self {
            cfg: cfg.clone(),
            image_encoder: ImageEncoder::new(cfg, vb.pp("image_encoder"))?,
            agent_encoder: AgentEncoder::new(cfg, vb.pp("agent_encoder"))?,
            map_encoder: MapEncoder::new(cfg, vb.pp("map_encoder"))?,
            ego_encoder: EgoEncoder::new(cfg, vb.pp("ego_encoder"))?,
            traj_encoder: TrajectoryEncoder::new(cfg, vb.pp("traj_encoder"))?,
            ref_encoder: ReferenceEncoder::new(cfg, vb.pp("ref_encoder"))?,
            time_embedding: TimeEmbedding::new(cfg, vb.pp("time_embedding"))?,
            layers,
            heads: PlanningHeads::new(cfg, vb.pp("heads"))?,
            norm_scale,
            norm_center,
        })
    }

    pub fn config(&self) -> &PadgConfig {
        &self.cfg
    }

    /// Normalised `[.., 2]` → metres.
    pub fn denormalise(&self, x: &Tensor) -> Result<Tensor> {
        x.broadcast_mul(&self.norm_scale)?
            .broadcast_add(&self.norm_center)
    }

    /// Metres `[.., 2]` → normalised.
    pub fn normalise(&self, x: &Tensor) -> Result<Tensor> {
        x.broadcast_sub(&self.norm_center)?
            .broadcast_div(&self.norm_scale)
    }

    /// Image, agent and map features of a frame, once per frame.
    pub fn encode_scene(&self, scene: &SceneBatch) -> Result<SceneContext> {
        let levels = self.image_encoder.forward(&scene.images)?;
        let agents = self
            .agent_encoder
            .forward(&scene.agents, &scene.agent_valid)?;
        let map = self.map_encoder.forward(&scene.map, &scene.map_valid)?;
        let memories = self
            .layers
            .iter()
            .map(|l| l.project_memories(&agents, &map))
            .collect::<Result<_>>()?;
        let features = scene_features(&levels, scene.batch)?;
        Ok(SceneContext {
            batch: scene.batch,
            features,
            modes: scene.anchors.dim(1)?,
            ego: self.ego_encoder.forward(&scene.ego)?,
            memories,
            levels,
            cameras: scene.cameras.clone(),
            n_cams: scene.n_cameras,
            anchors: scene.anchors.clone(),
        })
    }

    /// Encodes the anchors (`F_τa`, per-layer keys) and the reference trajectories (`F_ref`,
    /// added to the ego query). Both normalised `[B, M, T, 2]`; without a reference the anchors
    /// serve as reference ("drawn from anchor plans" at inference).
    pub fn encode_guidance(
        &self,
        ctx: &SceneContext,
        anchors: &Tensor,
        ref_traj: Option<&Tensor>,
    ) -> Result<EncodedGuidance> {
        let (b, m, t, _) = anchors.dims4()?;
        let anchor_tokens = self
            .traj_encoder
            .forward(&anchors.reshape((b * m, t, 2))?)?
            .tokens;
        let anchors_kv = self
            .layers
            .iter()
            .map(|l| l.project_anchors(&anchor_tokens))
            .collect::<Result<_>>()?;
        let reference = ref_traj.unwrap_or(anchors);
        let f_ref = self
            .ref_encoder
            .forward(&reference.reshape((b * m, t, 2))?)?
            .reshape((b, m, ()))?;
        let query = ctx.ego.broadcast_add(&f_ref)?;
        Ok(EncodedGuidance {
            anchors: anchors_kv,
            query,
        })
    }

    /// One denoiser evaluation: noisy trajectories `x_t` (normalised `[B, M, T, 2]`) at steps
    /// `t` (one per scene) → `(x̂0 normalised [B, M, T, 2], scores [B, M])`.
    pub fn denoise(
        &self,
        ctx: &SceneContext,
        x_t: &Tensor,
        t: &[usize],
        anchors: &Tensor,
        ref_traj: Option<&Tensor>,
    ) -> Result<(Tensor, Tensor)> {
        let guidance = self.encode_guidance(ctx, anchors, ref_traj)?;
        self.denoise_guided(ctx, &guidance, x_t, t)
    }

    /// [`Padg::denoise`] with anchors and references already encoded.
    pub fn denoise_guided(
        &self,
        ctx: &SceneContext,
        guidance: &EncodedGuidance,
        x_t: &Tensor,
        t: &[usize],
    ) -> Result<(Tensor, Tensor)> {
        let (b, m, horizon, _) = x_t.dims4()?;
        if t.len() != b {
            candle_core::bail!("{} timesteps for a batch of {b}", t.len());
        }
        let time = self.time_embedding.forward(t, x_t.device())?;
        let mut f = self
            .traj_encoder
            .forward(&x_t.reshape((b * m, horizon, 2))?)?
            .pooled;
        let mut traj = self.denormalise(x_t)?; // absolute waypoints, metres
        for (layer, (memories, anchors)) in self
            .layers
            .iter()
            .zip(ctx.memories.iter().zip(&guidance.anchors))
        {
            let host_traj = traj.flatten_all()?.to_vec1::<f32>()?;
            let inputs = DecoderInputs {
                query: &guidance.query,
                traj: &host_traj,
                modes: m,
                levels: &ctx.levels,
                features: &ctx.features,
                cameras: &ctx.cameras,
                n_cams: ctx.n_cams,
                memories,
                anchors,
                time: &time,
            };
            f = layer.forward(&f, &inputs)?;
            // CumulativeSum: per-step displacement corrections → absolute waypoints
            traj = (traj + self.heads.displacement(&f, b, m)?.cumsum(2)?)?;
        }
        let scores = self.heads.score(&f, b, m)?;
        Ok((self.normalise(&traj)?, scores))
    }
}
