#!/usr/bin/env python3
"""PyTorch peer of PADG (padg/ in candle): the same network, written independently from the
paper-level description in padg/src, loading diver's safetensors weights.

Why: an independent implementation checks the candle model (a divergence is a bug in one of
them) and gives `diver bench planner` a same-machine speed reference (issue 14).

Input is a "case" safetensors file written by `diver_padg::peer_case` (the model-ready
`SceneBatch` tensors, cameras, the sampler's noise and, for `check`, diver's outputs); the
sampler settings travel in its metadata. Commands:

  padg_torch.py run WEIGHTS CASE OUT      run the sampler, write modes/scores/chain/log_probs
  padg_torch.py bench WEIGHTS CASE1 CASE8 --threads N --iters I --batch-iters J
                                          print {"torch_plan_ms_p50", "torch_batch8_plans_per_s"}
"""

import argparse
import json
import math
import sys
import time

try:
    import torch
    import torch.nn.functional as F
except ImportError:  # the Rust side turns this exit code into "pip install torch"
    print("padg_torch.py needs PyTorch: pip install torch", file=sys.stderr)
    sys.exit(3)
from safetensors.torch import load_file, save_file
from safetensors import safe_open

FEATURE_STRIDES = (4, 8)
MIN_DEPTH = 0.1


class Cfg:
    def __init__(self, meta):
        self.d = int(meta["d_model"])
        self.heads = int(meta["n_heads"])
        self.horizon = int(meta["horizon"])
        self.pe_freqs = int(meta["pe_freqs"])
        self.heights = [float(h) for h in json.loads(meta["pooler_heights"])]
        self.n_layers = int(meta["n_decoder_layers"])
        self.n_enc_layers = int(meta["n_traj_encoder_layers"])
        self.norm = json.loads(meta["norm"])  # [x_center, x_scale, y_center, y_scale]
        self.train_steps = int(meta["train_steps"])
        self.beta_start = float(meta["beta_start"])
        self.beta_end = float(meta["beta_end"])
        self.trunc_step = int(meta["trunc_step"])
        self.steps = int(meta["steps"])
        self.eta = float(meta["eta"])
        self.std_floor = float(meta["std_floor"])
        # The last step takes its mean even when stochastic (diver's SamplerConfig::final_mean).
        self.final_mean = meta.get("final_mean", "false") == "true"
        # The anchors are noised to the truncation step (diver's SamplerConfig::anchor_noise).
        self.anchor_noise = meta.get("anchor_noise", "true") == "true"


def linear(w, p, x):
    return F.linear(x, w[p + ".weight"], w[p + ".bias"])


def mlp(w, p, x):
    return linear(w, p + ".fc2", F.silu(linear(w, p + ".fc1", x)))


def layer_norm(w, p, x):
    return F.layer_norm(x, (x.shape[-1],), w[p + ".gamma"], w[p + ".beta"], 1e-5)


class Attention:
    def __init__(self, w, p, heads):
        self.w, self.p, self.heads = w, p, heads

    def split(self, x):
        n, l, d = x.shape
        return x.reshape(n, l, self.heads, d // self.heads).transpose(1, 2)

    def project(self, memory, valid):
        k = self.split(linear(self.w, self.p + ".k", memory))
        v = self.split(linear(self.w, self.p + ".v", memory))
        bias = None
        if valid is not None:
            bias = (valid * 1e4 - 1e4).reshape(valid.shape[0], 1, 1, valid.shape[1])
        return k, v, bias

    def attend(self, query, mem):
        k, v, bias = mem
        n, lq, d = query.shape
        q = self.split(linear(self.w, self.p + ".q", query))
        s = q @ k.transpose(2, 3) / math.sqrt(d // self.heads)
        if bias is not None:
            s = s + bias
        ctx = (torch.softmax(s, -1) @ v).transpose(1, 2).reshape(n, lq, d)
        return linear(self.w, self.p + ".out", ctx)


class Padg:
    def __init__(self, weights, cfg):
        self.w, self.cfg = weights, cfg
        half = cfg.pe_freqs / 2.0
        self.freqs = torch.tensor(
            [math.pi * 2.0 ** (k - half) for k in range(cfg.pe_freqs)], dtype=torch.float32
        )
        n = cfg.norm
        self.center = torch.tensor([n[0], n[2]], dtype=torch.float32)
        self.scale = torch.tensor([n[1], n[3]], dtype=torch.float32)
        # DDPM scaled-linear betas, in f64 like the Rust schedule
        s, e, steps = math.sqrt(cfg.beta_start), math.sqrt(cfg.beta_end), cfg.train_steps
        prod, self.acp = 1.0, []
        for i in range(steps):
            b = s + (e - s) * i / (steps - 1)
            prod *= 1.0 - b * b
            self.acp.append(prod)

    # --- encoders -----------------------------------------------------------------------
    def pe(self, traj):
        n, t, _ = traj.shape
        phase = traj.unsqueeze(-1) * self.freqs
        return torch.cat([phase.sin(), phase.cos()], -1).reshape(n, t, -1)

    def traj_encoder(self, traj):
        w = self.w
        x = linear(w, "traj_encoder.embed", self.pe(traj)) + w["traj_encoder.step_embed"]
        for i in range(self.cfg.n_enc_layers):
            p = f"traj_encoder.layer{i}"
            h = layer_norm(w, p + ".norm1", x)
            a = Attention(w, p + ".attn", self.cfg.heads)
            x = x + a.attend(h, a.project(h, None))
            x = x + mlp(w, p + ".ffn", layer_norm(w, p + ".norm2", x))
        return x, x.mean(1)

    def tokens(self, p, feats, valid):
        b = feats.shape[0]
        tok = layer_norm(self.w, p + ".norm", mlp(self.w, p + ".mlp", feats))
        null = self.w[p + ".null_token"].expand(b, 1, tok.shape[2])
        ones = torch.ones(b, 1, dtype=valid.dtype)
        return torch.cat([null, tok], 1), torch.cat([ones, valid], 1)

    def image_levels(self, images):
        w = self.w
        x = images
        maps = []
        for s in ("stage1", "stage2", "stage3"):
            x = F.silu(F.conv2d(x, w[f"image_encoder.{s}.weight"], w[f"image_encoder.{s}.bias"],
                                stride=2, padding=1))
            maps.append(x)
        levels = []
        for m, p, stride in ((maps[1], "proj4", 4), (maps[2], "proj8", 8)):
            f = F.conv2d(m, w[f"image_encoder.{p}.weight"], w[f"image_encoder.{p}.bias"])
            n, d, h, ww = f.shape
            levels.append((f.permute(0, 2, 3, 1).reshape(n * h * ww, d), h, ww, stride))
        return levels

    def encode_scene(self, case):
        cfg, w = self.cfg, self.w
        ctx = {"levels": self.image_levels(case["x_images"])}
        agents = self.tokens("agent_encoder", case["x_agents"], case["x_agent_valid"])
        mp = self.tokens("map_encoder", case["x_map"], case["x_map_valid"])
        ctx["memories"] = []
        for i in range(cfg.n_layers):
            aa = Attention(w, f"decoder{i}.agent_attn", cfg.heads)
            ma = Attention(w, f"decoder{i}.map_attn", cfg.heads)
            ctx["memories"].append((aa.project(*agents), ma.project(*mp)))
        ego = layer_norm(w, "ego_encoder.norm", mlp(w, "ego_encoder.mlp", case["x_ego"]))
        ctx["ego"] = ego.unsqueeze(1)
        ctx["cam_k"] = case["x_cam_k"].reshape(-1, 3, 3)
        ctx["cam_t"] = case["x_cam_t"].reshape(-1, 4, 4)
        return ctx

    def guidance(self, ctx, anchors):
        b, m, t, _ = anchors.shape
        tokens, _ = self.traj_encoder(anchors.reshape(b * m, t, 2))
        kv = [
            Attention(self.w, f"decoder{i}.anchor_attn", self.cfg.heads).project(tokens, None)
            for i in range(self.cfg.n_layers)
        ]
        f_ref = mlp(self.w, "ref_encoder.mlp", self.pe(anchors.reshape(b * m, t, 2)).reshape(b * m, -1))
        return kv, ctx["ego"] + f_ref.reshape(b, m, -1)

    def time_embedding(self, steps):
        d = self.cfg.d
        half = d // 2
        fr = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
        st = torch.tensor(steps, dtype=torch.float32).unsqueeze(1) * fr
        e = torch.cat([st.sin(), st.cos(), torch.zeros(len(steps), d - 2 * half)], 1)
        return F.silu(mlp(self.w, "time_embedding.mlp", e))

    # --- TrajPooler ---------------------------------------------------------------------
    def pool(self, i, f, traj, ctx, modes):
        """f [N, d]; traj metres [N, T, 2] → f + MLP(Σ α·w·F)."""
        cfg, w = self.cfg, self.w
        n, t, _ = traj.shape
        nh = len(cfg.heights)
        nc = ctx["cam_k"].shape[0] // (n // modes)
        z = torch.tensor(cfg.heights, dtype=torch.float32)
        # points [N, T·H, 3], waypoint-major then height
        pts = torch.cat(
            [traj.unsqueeze(2).expand(n, t, nh, 2), z.view(1, 1, nh, 1).expand(n, t, nh, 1)], 3
        ).reshape(n, t * nh, 3)
        scene = torch.arange(n) // modes
        image = scene.unsqueeze(1) * nc + torch.arange(nc)  # [N, NC]
        tm, km = ctx["cam_t"][image], ctx["cam_k"][image]  # [N, NC, 4, 4], [N, NC, 3, 3]
        cam = torch.einsum("ncij,npj->ncpi", tm[:, :, :3, :3], pts) + tm[:, :, None, :3, 3]
        in_front = cam[..., 2] > MIN_DEPTH  # NaN compares false
        hpix = torch.einsum("ncij,ncpj->ncpi", km, cam)
        u, v = hpix[..., 0] / hpix[..., 2], hpix[..., 1] / hpix[..., 2]  # [N, NC, P]
        logits = linear(w, f"decoder{i}.traj_pooler.attn", f)  # [N, P·L], point-major
        alpha = torch.softmax(logits, -1).reshape(n, t * nh, len(ctx["levels"]))
        pooled = torch.zeros(n, cfg.d)
        for li, (flat, h, ww, stride) in enumerate(ctx["levels"]):
            fx, fy = u / stride, v / stride
            x0, y0 = torch.floor(fx), torch.floor(fy)
            wx, wy = fx - x0, fy - y0
            corners = []
            for dx, dy, wt in ((0, 0, (1 - wx) * (1 - wy)), (1, 0, wx * (1 - wy)),
                               (0, 1, (1 - wx) * wy), (1, 1, wx * wy)):
                x, y = x0 + dx, y0 + dy
                ok = (x >= 0) & (y >= 0) & (x < ww) & (y < h) & in_front
                wt = torch.where(ok, wt, torch.zeros_like(wt))
                xi = torch.where(ok, x, torch.zeros_like(x)).long()
                yi = torch.where(ok, y, torch.zeros_like(y)).long()
                row = (image.unsqueeze(2) * h + yi) * ww + xi
                corners.append((row, wt, ok & (wt > 0)))
            seen = corners[0][2] | corners[1][2] | corners[2][2] | corners[3][2]  # [N, NC, P]
            share = 1.0 / seen.sum(1, keepdim=True).clamp(min=1).float()
            a = alpha[:, :, li].unsqueeze(1)  # [N, 1, P]
            for row, wt, _ in corners:
                coef = torch.where(seen, wt * share, torch.zeros_like(wt)) * a  # [N, NC, P]
                feats = flat[row.reshape(-1)].reshape(n, -1, cfg.d)
                pooled = pooled + (coef.reshape(n, 1, -1) @ feats).squeeze(1)
        return f + mlp(w, f"decoder{i}.traj_pooler.mlp", pooled)

    # --- denoiser -----------------------------------------------------------------------
    def layer(self, i, f, traj, ctx, kv, query, time_e):
        cfg, w = self.cfg, self.w
        b, m, d = query.shape
        p = f"decoder{i}"
        f = self.pool(i, f, traj.reshape(b * m, cfg.horizon, 2), ctx, m).reshape(b, m, d)
        agents, mp = ctx["memories"][i]
        aa = Attention(w, p + ".agent_attn", cfg.heads)
        f = f + aa.attend(layer_norm(w, p + ".norm_agent", query + f), agents)
        ma = Attention(w, p + ".map_attn", cfg.heads)
        f = f + ma.attend(layer_norm(w, p + ".norm_map", query + f), mp)
        f = f.reshape(b * m, 1, d)
        an = Attention(w, p + ".anchor_attn", cfg.heads)
        f = (f + an.attend(layer_norm(w, p + ".norm_anchor", f), kv[i])).reshape(b, m, d)
        f = f + mlp(w, p + ".ffn", layer_norm(w, p + ".norm_ffn", f))
        mods = linear(w, p + ".modulation", time_e).unsqueeze(1)
        return (f * (mods[..., :d] + 1.0) + mods[..., d:]).reshape(b * m, d)

    def denoise(self, ctx, kv, query, x_t, t):
        b, m, hz, _ = x_t.shape
        time_e = self.time_embedding([t] * b)
        _, f = self.traj_encoder(x_t.reshape(b * m, hz, 2))
        traj = x_t * self.scale + self.center
        for i in range(self.cfg.n_layers):
            f = self.layer(i, f, traj, ctx, kv, query, time_e)
            disp = mlp(self.w, "heads.regression_head", f).reshape(b, m, hz, 2)
            traj = traj + disp.cumsum(2)
        scores = mlp(self.w, "heads.score_head", f).reshape(b, m)
        return (traj - self.center) / self.scale, scores

    # --- truncated DDIM -----------------------------------------------------------------
    def alpha(self, t):
        return 1.0 if t is None else self.acp[min(t, len(self.acp) - 1)]

    def sample(self, case):
        cfg = self.cfg
        ctx = self.encode_scene(case)
        anchors = case["x_anchors"]
        t0, s = cfg.trunc_step, cfg.steps
        ts = [round(t0 * (s - i) / s) for i in range(s + 1)]
        kv, query = self.guidance(ctx, anchors)
        a0 = self.alpha(ts[0])
        x = anchors * math.sqrt(a0)
        if cfg.anchor_noise:
            x = x + case["noise0"] * math.sqrt(1 - a0)
        chain, lps, scores = [x], [], None
        for i in range(s):
            prev = ts[i + 1] if i + 1 < s else None
            a_t, a_p = self.alpha(ts[i]), self.alpha(prev)
            sig = cfg.eta * math.sqrt((1 - a_p) / (1 - a_t)) * math.sqrt(max(1 - a_t / a_p, 0.0))
            eps_scale = math.sqrt(max(1 - a_p - sig * sig, 0.0)) / math.sqrt(1 - a_t)
            std = max(sig, cfg.std_floor)
            x0, scores = self.denoise(ctx, kv, query, x, ts[i])
            mu = x0.clamp(-1, 1) * (math.sqrt(a_p) - eps_scale * math.sqrt(a_t)) + x * eps_scale
            draws = cfg.eta > 0 and not (cfg.final_mean and i + 1 == s)
            nxt = mu + case[f"noise{i + 1}"] * std if draws else mu
            z = (nxt - mu) / std
            lps.append((-0.5 * z * z - math.log(std) - 0.5 * math.log(2 * math.pi)).sum((-1, -2)))
            chain.append(nxt)
            x = nxt
        return {
            "y_modes": x * self.scale + self.center,
            "y_scores": scores,
            "y_chain": torch.stack(chain),
            "y_log_probs": torch.stack(lps),
        }


def load_case(path):
    with safe_open(path, "pt") as f:
        meta = f.metadata() or {}
    return load_file(path), Cfg(meta)


def cmd_run(a):
    case, cfg = load_case(a.case)
    torch.set_num_threads(a.threads)
    model = Padg(load_file(a.weights), cfg)
    with torch.inference_mode():
        out = model.sample(case)
    save_file({k: v.contiguous() for k, v in out.items()}, a.out)


def cmd_bench(a):
    torch.set_num_threads(a.threads)
    weights = load_file(a.weights)
    case1, cfg = load_case(a.case1)
    case8, cfg8 = load_case(a.case8)
    m1, m8 = Padg(weights, cfg), Padg(weights, cfg8)
    with torch.inference_mode():
        for _ in range(10):
            m1.sample(case1)
        ms = []
        for _ in range(a.iters):
            t = time.perf_counter()
            m1.sample(case1)
            ms.append((time.perf_counter() - t) * 1e3)
        ms.sort()
        m8.sample(case8)
        t = time.perf_counter()
        for _ in range(a.batch_iters):
            m8.sample(case8)
        b8 = 8 * a.batch_iters / (time.perf_counter() - t)
    p50 = ms[round((len(ms) - 1) * 0.5)]
    print(json.dumps({"torch_plan_ms_p50": p50, "torch_batch8_plans_per_s": b8,
                      "torch_threads": torch.get_num_threads(), "torch_version": torch.__version__}))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("weights")
    r.add_argument("case")
    r.add_argument("out")
    r.add_argument("--threads", type=int, default=1)
    b = sub.add_parser("bench")
    b.add_argument("weights")
    b.add_argument("case1")
    b.add_argument("case8")
    b.add_argument("--threads", type=int, default=1)
    b.add_argument("--iters", type=int, default=200)
    b.add_argument("--batch-iters", type=int, default=20)
    a = ap.parse_args()
    {"run": cmd_run, "bench": cmd_bench}[a.cmd](a)


if __name__ == "__main__":
    main()
