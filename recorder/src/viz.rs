//! Foxglove channels built from parsed frames: what a person looks at, next to the exact
//! channels that a program replays. Scene entities are placed in the ego frame of their world
//! (`ego<k>`), located by a `world → ego<k>` transform at the same timestamp; map lanes live in
//! `world`. Everything is stamped with the message's log time, so Foxglove finds the transform.

use diver_bus::schema;
use foxglove::messages::{
    Color, CubePrimitive, FrameTransform, LinePrimitive, Point3, Pose, Quaternion, RawImage,
    SceneEntity, SceneUpdate, Timestamp, Vector3,
};
use serde_json::{Value, json};

use diver_bus::FrameView;

/// The Foxglove schema a visualisation channel uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum VizKind {
    SceneUpdate,
    FrameTransform,
    RawImage,
    /// JSON object for Foxglove's Plot panel (`json` encoding, permissive `jsonschema`).
    Json,
}

/// One message for a visualisation channel.
#[derive(Debug, Clone)]
pub struct VizMessage {
    pub topic: String,
    pub kind: VizKind,
    pub data: Vec<u8>,
}

/// The schema of a visualisation kind: the foxglove crate's FileDescriptorSet for protobuf
/// kinds, a permissive JSON schema for plot channels.
pub fn schema(kind: VizKind) -> foxglove::Schema {
    use foxglove::Encode;
    use foxglove::messages::{FrameTransform, RawImage, SceneUpdate};
    let schema = match kind {
        VizKind::SceneUpdate => SceneUpdate::get_schema(),
        VizKind::FrameTransform => FrameTransform::get_schema(),
        VizKind::RawImage => RawImage::get_schema(),
        VizKind::Json => None,
    };
    schema.unwrap_or_else(|| {
        foxglove::Schema::new(
            "diver.PlotJson",
            "jsonschema",
            br#"{"type":"object","additionalProperties":true}"#.to_vec(),
        )
    })
}

/// The message encoding of a visualisation kind's channel.
pub fn encoding(kind: VizKind) -> &'static str {
    match kind {
        VizKind::Json => "json",
        _ => "protobuf",
    }
}

/// Height of the boxes drawn for ego and agents (the bus carries 2-D boxes).
const BOX_HEIGHT: f64 = 1.5;
/// The frame every world-frame entity (map, transforms' parent) lives in.
pub const WORLD_FRAME: &str = "world";

/// The ego frame of world `k`.
pub fn ego_frame(world: u64) -> String {
    format!("ego{world}")
}

fn stamp(log_time_ns: u64) -> Timestamp {
    let sec = u32::try_from(log_time_ns / 1_000_000_000).unwrap_or(u32::MAX);
    Timestamp::new_checked(sec, (log_time_ns % 1_000_000_000) as u32).unwrap_or(Timestamp::MAX)
}

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

fn yaw_quaternion(yaw: f64) -> Quaternion {
    Quaternion {
        x: 0.0,
        y: 0.0,
        z: (yaw / 2.0).sin(),
        w: (yaw / 2.0).cos(),
    }
}

fn pose(x: f64, y: f64, z: f64, yaw: f64) -> Pose {
    Pose {
        position: Some(Vector3 { x, y, z }),
        orientation: Some(yaw_quaternion(yaw)),
    }
}

fn cube(x: f64, y: f64, yaw: f64, length: f64, width: f64, color: Color) -> CubePrimitive {
    CubePrimitive {
        pose: Some(pose(x, y, BOX_HEIGHT / 2.0, yaw)),
        size: Some(Vector3 {
            x: length,
            y: width,
            z: BOX_HEIGHT,
        }),
        color: Some(color),
    }
}

fn line(points: Vec<Point3>, thickness: f64, color: Color) -> LinePrimitive {
    LinePrimitive {
        r#type: foxglove::messages::line_primitive::Type::LineStrip as i32,
        pose: Some(pose(0.0, 0.0, 0.0, 0.0)),
        thickness,
        scale_invariant: false,
        points,
        color: Some(color),
        ..Default::default()
    }
}

fn p3(x: f32, y: f32, z: f64) -> Point3 {
    Point3 {
        x: x as f64,
        y: y as f64,
        z,
    }
}

/// A trajectory `[T, 2]` in the ego frame as a line from the ego origin.
fn trajectory_line(xy: &[f32], z: f64, thickness: f64, color: Color) -> LinePrimitive {
    let mut pts = vec![p3(0.0, 0.0, z)];
    pts.extend(xy.chunks_exact(2).map(|p| p3(p[0], p[1], z)));
    line(pts, thickness, color)
}

/// Polylines `[N, P, 3]` (x, y, valid) as lines, split wherever a point is invalid.
fn polylines(data: &[f32], shape: &[usize], thickness: f64, color: Color) -> Vec<LinePrimitive> {
    let p = shape.get(1).copied().unwrap_or(0);
    if p == 0 || shape.get(2) != Some(&3) {
        return Vec::new();
    }
    let mut out = Vec::new();
    for poly in data.chunks_exact(p * 3) {
        let mut run = Vec::new();
        for pt in poly.chunks_exact(3) {
            if pt[2] > 0.5 {
                run.push(p3(pt[0], pt[1], 0.02));
            } else if run.len() >= 2 {
                out.push(line(std::mem::take(&mut run), thickness, color));
            } else {
                run.clear();
            }
        }
        if run.len() >= 2 {
            out.push(line(run, thickness, color));
        }
    }
    out
}

fn entity(id: &str, frame: &str, log_time_ns: u64) -> SceneEntity {
    SceneEntity {
        timestamp: Some(stamp(log_time_ns)),
        frame_id: frame.to_string(),
        id: id.to_string(),
        frame_locked: false,
        ..Default::default()
    }
}

fn encode_proto(topic: String, kind: VizKind, msg: &impl prost::Message) -> VizMessage {
    VizMessage {
        topic,
        kind,
        data: msg.encode_to_vec(),
    }
}

fn agent_color(class: f32) -> Color {
    match class.round() as i32 {
        0 => rgba(1.0, 0.55, 0.1, 0.8),
        1 => rgba(0.9, 0.2, 0.9, 0.8),
        2 => rgba(1.0, 0.9, 0.2, 0.8),
        _ => rgba(0.6, 0.6, 0.6, 0.8),
    }
}

/// A scene frame: the `world → ego<k>` transform, ego + agents as cubes, GT and reference
/// GTs as lines, and one RawImage per camera. Lanes are returned separately by
/// [`scene_lanes`] so the caller can throttle them.
pub fn scene(view: &FrameView<'_>, log_time_ns: u64) -> Vec<VizMessage> {
    let world = view.header().frame_id;
    let frame = ego_frame(world);
    let mut out = Vec::new();
    if let Ok(ego) = view.f32(schema::scene::EGO.name)
        && ego.data.len() >= 8
    {
        let e = ego.data;
        let tf = FrameTransform {
            timestamp: Some(stamp(log_time_ns)),
            parent_frame_id: WORLD_FRAME.to_string(),
            child_frame_id: frame.clone(),
            translation: Some(Vector3 {
                x: e[0] as f64,
                y: e[1] as f64,
                z: 0.0,
            }),
            rotation: Some(yaw_quaternion(e[2] as f64)),
        };
        out.push(encode_proto("/tf".into(), VizKind::FrameTransform, &tf));
    }
    let mut update = SceneUpdate::default();
    if let Ok(ego) = view.f32(schema::scene::EGO.name)
        && ego.data.len() >= 8
    {
        let mut ent = entity(schema::scene::EGO.name, &frame, log_time_ns);
        let (l, w) = (ego.data[6] as f64, ego.data[7] as f64);
        ent.cubes
            .push(cube(0.0, 0.0, 0.0, l, w, rgba(0.2, 0.5, 1.0, 0.9)));
        update.entities.push(ent);
    }
    if let Ok(agents) = view.f32(schema::scene::AGENTS.name) {
        let mut ent = entity(schema::scene::AGENTS.name, &frame, log_time_ns);
        for a in agents.data.chunks_exact(10).filter(|a| a[8] > 0.5) {
            let c = agent_color(a[7]);
            ent.cubes.push(cube(
                a[0] as f64,
                a[1] as f64,
                a[2] as f64,
                a[5] as f64,
                a[6] as f64,
                c,
            ));
        }
        update.entities.push(ent);
    }
    if let Ok(gt) = view.f32(schema::scene::GT.name) {
        let mut ent = entity(schema::scene::GT.name, &frame, log_time_ns);
        ent.lines.push(trajectory_line(
            gt.data,
            0.05,
            0.25,
            rgba(0.1, 0.9, 0.2, 1.0),
        ));
        update.entities.push(ent);
    }
    if let Ok(refs) = view.f32(schema::scene::REF_GTS.name) {
        let per = refs.shape().get(1..).map(|s| s.iter().product::<usize>());
        let n_valid = view
            .i32(schema::scene::INFO.name)
            .ok()
            .and_then(|i| i.data.get(schema::scene::info::N_REF_VALID).copied())
            .filter(|n| *n > 0)
            .map(|n| n as usize);
        if let Some(per) = per.filter(|p| *p > 0) {
            let mut ent = entity(schema::scene::REF_GTS.name, &frame, log_time_ns);
            for r in refs
                .data
                .chunks_exact(per)
                .take(n_valid.unwrap_or(usize::MAX))
            {
                ent.lines
                    .push(trajectory_line(r, 0.04, 0.08, rgba(0.8, 0.8, 0.8, 0.7)));
            }
            update.entities.push(ent);
        }
    }
    out.push(encode_proto(
        format!("/viz/w{world}/scene"),
        VizKind::SceneUpdate,
        &update,
    ));
    if let Ok(cams) = view.u8(schema::scene::CAMERAS.name)
        && let [nc, h, w, 3] = *cams.shape()
    {
        let bytes = h * w * 3;
        for c in 0..nc {
            let img = RawImage {
                timestamp: Some(stamp(log_time_ns)),
                frame_id: format!("w{world}_cam{c}"),
                width: w as u32,
                height: h as u32,
                encoding: "rgb8".into(),
                step: (w * 3) as u32,
                data: foxglove::bytes::Bytes::copy_from_slice(
                    &cams.data[c * bytes..(c + 1) * bytes],
                ),
            };
            out.push(encode_proto(
                format!("/viz/w{world}/cam{c}"),
                VizKind::RawImage,
                &img,
            ));
        }
    }
    out
}

/// Quaternion (x, y, z, w) of a row-major 3×3 rotation matrix (Shepperd's method).
fn matrix_quaternion(r: [[f64; 3]; 3]) -> Quaternion {
    let trace = r[0][0] + r[1][1] + r[2][2];
    let (x, y, z, w) = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        (
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
            s / 4.0,
        )
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
        (
            s / 4.0,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[2][1] - r[1][2]) / s,
        )
    } else if r[1][1] > r[2][2] {
        let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
        (
            (r[0][1] + r[1][0]) / s,
            s / 4.0,
            (r[1][2] + r[2][1]) / s,
            (r[0][2] - r[2][0]) / s,
        )
    } else {
        let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
        (
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            s / 4.0,
            (r[1][0] - r[0][1]) / s,
        )
    };
    let n = (x * x + y * y + z * z + w * w)
        .sqrt()
        .max(f64::MIN_POSITIVE);
    Quaternion {
        x: x / n,
        y: y / n,
        z: z / n,
        w: w / n,
    }
}

/// `ego<k> → w<k>_cam<c>` transforms from the scene's `cam_t` (camera-from-ego), so the
/// RawImage channels sit on their cameras in Foxglove's 3D panel. The pose of the camera in
/// the ego frame is the inverse: rotation Rᵀ, translation −Rᵀt.
pub fn camera_transforms(view: &FrameView<'_>, log_time_ns: u64) -> Vec<VizMessage> {
    let world = view.header().frame_id;
    let Ok(cam_t) = view.f32(schema::scene::CAM_T.name) else {
        return Vec::new();
    };
    cam_t
        .data
        .chunks_exact(16)
        .enumerate()
        .map(|(c, m)| {
            let r = |i: usize, j: usize| m[4 * i + j] as f64;
            let rt = [
                [r(0, 0), r(1, 0), r(2, 0)],
                [r(0, 1), r(1, 1), r(2, 1)],
                [r(0, 2), r(1, 2), r(2, 2)],
            ];
            let t = [r(0, 3), r(1, 3), r(2, 3)];
            let tr = |i: usize| -(rt[i][0] * t[0] + rt[i][1] * t[1] + rt[i][2] * t[2]);
            let tf = FrameTransform {
                timestamp: Some(stamp(log_time_ns)),
                parent_frame_id: ego_frame(world),
                child_frame_id: format!("w{world}_cam{c}"),
                translation: Some(Vector3 {
                    x: tr(0),
                    y: tr(1),
                    z: tr(2),
                }),
                rotation: Some(matrix_quaternion(rt)),
            };
            encode_proto("/tf".into(), VizKind::FrameTransform, &tf)
        })
        .collect()
}

/// The scene's lane centerlines, road edges and route (ego frame, not frame-locked, so they stay put
/// in the world once drawn) on their own topic, `/viz/w<k>/lanes`.
pub fn scene_lanes(view: &FrameView<'_>, log_time_ns: u64) -> Option<VizMessage> {
    let world = view.header().frame_id;
    let frame = ego_frame(world);
    let mut ent = entity(schema::map::LANES.name, &frame, log_time_ns);
    if let Ok(l) = view.f32(schema::scene::MAP_LANES.name) {
        ent.lines
            .extend(polylines(l.data, l.shape(), 0.08, rgba(0.9, 0.9, 0.5, 0.6)));
    }
    if let Ok(e) = view.f32(schema::scene::MAP_EDGES.name) {
        ent.lines
            .extend(polylines(e.data, e.shape(), 0.12, rgba(1.0, 1.0, 1.0, 0.8)));
    }
    // The route near the ego (`[P, 3]`; absent in sessions recorded before it existed).
    if let Ok(r) = view.f32(schema::scene::ROUTE.name) {
        let shape = [1, r.shape().first().copied().unwrap_or(0), 3];
        ent.lines
            .extend(polylines(r.data, &shape, 0.25, rgba(0.2, 0.6, 1.0, 0.5)));
    }
    if ent.lines.is_empty() {
        return None;
    }
    let update = SceneUpdate {
        entities: vec![ent],
        ..Default::default()
    };
    Some(encode_proto(
        format!("/viz/w{world}/lanes"),
        VizKind::SceneUpdate,
        &update,
    ))
}

/// Colour of a mode by its score's rank in [0, 1] (red worst → green best).
fn score_color(t: f64) -> Color {
    rgba(1.0 - t, 0.3 + 0.6 * t, 0.2, 0.85)
}

/// A plan frame: the M modes as lines coloured by score, the chosen one thick and cyan; when
/// the world drove the deterministic plan instead (`plan_executed`), every mode thin and that
/// plan (`trajectory`) thick and cyan.
pub fn plan(view: &FrameView<'_>, log_time_ns: u64) -> Option<VizMessage> {
    let world = view.header().frame_id;
    let modes = view.f32(schema::plan::MODES.name).ok()?;
    let per: usize = modes.shape().get(1..)?.iter().product();
    if per == 0 {
        return None;
    }
    let scores = view
        .f32(schema::plan::SCORES.name)
        .ok()
        .map(|s| s.data.to_vec());
    let chosen = view
        .i32(schema::plan::CHOSEN.name)
        .ok()
        .and_then(|c| c.data.first().copied())
        .and_then(|c| usize::try_from(c).ok());
    let driven = schema::plan::executed(view)
        .ok()
        .flatten()
        .unwrap_or(false)
        .then(|| view.f32(schema::plan::TRAJECTORY.name).ok())
        .flatten();
    let (lo, hi) = scores
        .as_ref()
        .map(|s| {
            s.iter()
                .filter(|v| v.is_finite())
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| {
                    (a.min(*v), b.max(*v))
                })
        })
        .unwrap_or((0.0, 0.0));
    let mut ent = entity(schema::plan::MODES.name, &ego_frame(world), log_time_ns);
    for (m, xy) in modes.data.chunks_exact(per).enumerate() {
        let t = match scores.as_ref().and_then(|s| s.get(m)) {
            Some(v) if hi > lo => ((v - lo) / (hi - lo)) as f64,
            _ => 1.0,
        };
        if Some(m) == chosen && driven.is_none() {
            continue;
        }
        ent.lines
            .push(trajectory_line(xy, 0.08, 0.12, score_color(t)));
    }
    let thick = match &driven {
        Some(t) => Some(t.data),
        None => chosen.and_then(|c| modes.data.chunks_exact(per).nth(c)),
    };
    if let Some(xy) = thick {
        ent.lines
            .push(trajectory_line(xy, 0.12, 0.4, rgba(0.0, 0.9, 1.0, 1.0)));
    }
    let update = SceneUpdate {
        entities: vec![ent],
        ..Default::default()
    };
    Some(encode_proto(
        format!("/viz/w{world}/plan"),
        VizKind::SceneUpdate,
        &update,
    ))
}

/// A map frame (world frame lanes and edges) as `/viz/map`.
pub fn map(view: &FrameView<'_>, log_time_ns: u64) -> Option<VizMessage> {
    let mut ent = entity("map", WORLD_FRAME, log_time_ns);
    if let Ok(l) = view.f32(schema::map::LANES.name) {
        ent.lines
            .extend(polylines(l.data, l.shape(), 0.1, rgba(0.9, 0.9, 0.5, 0.6)));
    }
    if let Ok(e) = view.f32(schema::map::EDGES.name) {
        ent.lines
            .extend(polylines(e.data, e.shape(), 0.15, rgba(1.0, 1.0, 1.0, 0.9)));
    }
    let update = SceneUpdate {
        entities: vec![ent],
        ..Default::default()
    };
    Some(encode_proto(
        "/viz/map".into(),
        VizKind::SceneUpdate,
        &update,
    ))
}

/// Parses a `json` u8 tensor; `None` when absent or not JSON.
fn json_tensor(view: &FrameView<'_>, name: &str) -> Option<Value> {
    serde_json::from_slice(view.u8(name).ok()?.data).ok()
}

fn header_fields(view: &FrameView<'_>) -> Value {
    let h = view.header();
    json!({
        "frame_id": h.frame_id,
        "sequence": h.sequence,
        "sim_time_s": h.sim_time_ns as f64 * 1e-9,
        "weights_version": h.weights_version,
    })
}

/// Names of the reward terms, columns of `rewards` `[M, 6]`.
pub const REWARD_TERMS: [&str; 6] = ["r_div", "r_safe", "r_tc", "r_lk", "r_pdms", "total"];

/// A rewards frame as JSON for plotting: per-term means over modes, per-mode rows, summary.
pub fn rewards(view: &FrameView<'_>) -> Option<VizMessage> {
    let mut doc = header_fields(view);
    if let Ok(r) = view.f32(schema::rewards::REWARDS.name) {
        let rows: Vec<&[f32]> = r.data.chunks_exact(REWARD_TERMS.len()).collect();
        let n = rows.len().max(1) as f64;
        let mut mean = serde_json::Map::new();
        for (j, term) in REWARD_TERMS.iter().enumerate() {
            let m = rows.iter().map(|row| row[j] as f64).sum::<f64>() / n;
            mean.insert(term.to_string(), json!(m));
        }
        doc["mean"] = Value::Object(mean);
        doc["modes"] = json!(rows);
    }
    if let Some(s) = json_tensor(view, schema::json::JSON.name) {
        doc["summary"] = s;
    }
    json_message("/plot/rewards", &doc)
}

/// A JSON-carrying frame (metrics, episode) as `/plot/<topic>`, with the header fields added.
pub fn json_frame(view: &FrameView<'_>, topic: &str) -> Option<VizMessage> {
    let mut doc = header_fields(view);
    match json_tensor(view, schema::json::JSON.name)? {
        Value::Object(map) => {
            for (k, v) in map {
                doc[k] = v;
            }
        }
        other => doc["value"] = other,
    }
    json_message(&format!("/plot/{topic}"), &doc)
}

fn json_message(topic: &str, doc: &Value) -> Option<VizMessage> {
    Some(VizMessage {
        topic: topic.to_string(),
        kind: VizKind::Json,
        data: serde_json::to_vec(doc).ok()?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_matrices_become_unit_quaternions() {
        for yaw in [0.0f64, 0.7, -2.5, std::f64::consts::PI] {
            let (s, c) = yaw.sin_cos();
            let q = matrix_quaternion([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]);
            let want = yaw_quaternion(yaw);
            let dot = q.x * want.x + q.y * want.y + q.z * want.z + q.w * want.w;
            assert!(
                (dot.abs() - 1.0).abs() < 1e-9,
                "yaw {yaw}: {q:?} vs {want:?}"
            );
        }
        // Camera axes (x right, y down, z forward) from ego (x forward, y left, z up).
        let q = matrix_quaternion([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]);
        let n = q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w;
        assert!((n - 1.0).abs() < 1e-9);
    }

    /// The thick cyan line is what the world drove: the chosen mode, or the deterministic
    /// plan (`trajectory`) when the plan says it drove that one instead of a mode.
    #[test]
    fn the_thick_line_is_the_driven_plan() {
        use diver_bus::{FrameLayout, OwnedFrame, TensorsMut};
        use prost::Message;
        let sizes = schema::plan::PlanSizes {
            modes: 2,
            waypoints: 3,
            steps: 1,
        };
        let frame = |executed: i32| {
            let specs = schema::plan::layout(&sizes).unwrap();
            let mut f = OwnedFrame::with_layout(&FrameLayout::new(&specs).unwrap());
            f.f32_mut(schema::plan::MODES.name)
                .unwrap()
                .copy_from_slice(&[1.0, 0.0, 2.0, 0.0, 3.0, 0.0, 1.0, 1.0, 2.0, 1.0, 3.0, 1.0]);
            f.i32_mut(schema::plan::CHOSEN.name).unwrap()[0] = 1;
            f.f32_mut(schema::plan::TRAJECTORY.name)
                .unwrap()
                .copy_from_slice(&[1.0, 0.5, 2.0, 0.5, 3.0, 0.5]);
            f.i32_mut(schema::plan::EXECUTED.name).unwrap()[0] = executed;
            f
        };
        let lines = |executed: i32| {
            let f = frame(executed);
            let msg = plan(&f.view(false).unwrap(), 0).unwrap();
            let u = SceneUpdate::decode(msg.data.as_slice()).unwrap();
            u.entities[0].lines.clone()
        };
        let ys = |l: &LinePrimitive| l.points.last().map(|p| p.y).unwrap();
        let mode = lines(0);
        assert_eq!(mode.len(), 2);
        assert!(mode[1].thickness > mode[0].thickness);
        assert_eq!(ys(&mode[1]), 1.0, "the chosen mode");
        let det = lines(1);
        assert_eq!(det.len(), 3, "both modes and the driven plan");
        assert!(det[2].thickness > det[0].thickness && det[2].thickness > det[1].thickness);
        assert_eq!(ys(&det[2]), 0.5, "the deterministic plan");
    }
}
