"""Learned residuals of shadow skills: a small sequence model on top of the analytic prior.

The model (``ResidualModel``) reads the prior's predicted segment of one statement, per time
step: the TCP position relative to where the statement starts, the wrench, the normalized time
(phase) and, on every step, the statement's numeric arguments, its predicted log-duration and
success logit. A bidirectional GRU over the steps predicts corrections: per step a TCP position
and a wrench offset, and per statement a log-duration offset and a success-logit offset (the
end-of-statement probability of every time step follows from the duration, see
``eos_probability``). The output heads start at zero, so an untrained model is the prior.

It is a ``torch.nn.Module`` usable as ``ShadowSkill.residual``: ``model(out, args, state)``
returns the corrected ``SkillOutput`` and stays differentiable in the arguments. Joint
configurations (``q``) and the end state are the prior's. Saved as a plain ``torch.save`` of
``{"format", "config", "state_dict"}`` and loaded with ``weights_only=True`` (no code objects).

Recordings (see docs/learned-skills.md) are read into ``Sample``s by ``spidp.app.recordings``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import Tensor, nn

from spidp.lang.diagnostics import ConfigError
from spidp.shadow.skill import RobotState, SkillOutput

FORMAT = "spidp-residual/1"
SIDECAR_FORMAT = "spidp-recording/1"
EOS_STEPS = 50          # time steps of the end-of-statement grid over [0, horizon]
NUMERIC_KINDS = ("scalar", "vector", "int")


# ---------------------------------------------------------------- recordings
@dataclass
class Sample:
    """One executed statement of the trained skill: its prior and what was recorded."""

    file: str
    name: str
    args: dict[str, Any]            # slot -> number or list of numbers
    prior: SkillOutput              # K = 1
    start: np.ndarray               # (3,) TCP position at the start of the statement
    pos: np.ndarray                 # (N, 3) recorded TCP position at the prior's N phases
    wrench: np.ndarray              # (N, 6) recorded wrench at those phases
    duration: float                 # s, recorded
    success: float                  # 1 / 0


def numeric_slots(skill, name: str) -> list[str]:
    """The numeric (scalar, vector, int) slots of ``name`` in the skill's signatures."""
    for sig in skill.signatures:
        if sig.name == name:
            return [s.name for s in sig.slots if s.kind in NUMERIC_KINDS]
    raise KeyError(name)


# ---------------------------------------------------------------- the model
def _logit(p: Tensor) -> Tensor:
    p = p.clamp(1e-4, 1.0 - 1e-4)
    return torch.log(p) - torch.log1p(-p)


def arg_vector(args: Mapping[str, Any], layout: list[list], k: int, like: Tensor) -> Tensor:
    """(K, A) flattened numeric arguments in the model's layout ``[[slot, size], ...]``."""
    cols = []
    for name, size in layout:
        v = torch.as_tensor(args[name], dtype=like.dtype, device=like.device)
        if v.dim() == 0:
            v = v.reshape(1, 1)
        elif v.dim() == 1:
            v = v.reshape(-1, 1) if (v.numel() == k and size == 1) else v.reshape(1, -1)
        else:
            v = v.reshape(v.shape[0], -1)
        if v.shape[1] != size:
            v = v[:, :1].expand(v.shape[0], size) if v.shape[1] == 1 else v[:, :size]
        cols.append(v.expand(k, size))
    return torch.cat(cols, -1) if cols else like.new_zeros(k, 0)


class ResidualModel(nn.Module):
    """Corrections to a skill's prior; ``forward(out, args, state)`` as ``ShadowSkill.residual``."""

    def __init__(self, config: Mapping[str, Any]) -> None:
        super().__init__()
        self.config = dict(config)
        self.layout = [list(x) for x in self.config["args"]]
        n_args = sum(int(s) for _, s in self.layout)
        h = int(self.config.get("hidden", 32))
        self.n_features = 3 + 6 + 1 + n_args + 2
        self.register_buffer("feat_mean", torch.zeros(self.n_features, dtype=torch.float64))
        self.register_buffer("feat_std", torch.ones(self.n_features, dtype=torch.float64))
        self.gru = nn.GRU(self.n_features, h, batch_first=True, bidirectional=True).double()
        self.step_head = nn.Linear(2 * h, 9).double()
        self.seq_head = nn.Linear(2 * h, 2).double()
        for head in (self.step_head, self.seq_head):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    # features and corrections on plain tensors (training uses these directly)
    def features(self, out: SkillOutput, args: Mapping[str, Any]) -> Tensor:
        k, n = out.tcp.shape[:2]
        pos = out.tcp[..., :3, 3] - out.tcp[:, :1, :3, 3]
        phase = torch.linspace(0.0, 1.0, n, dtype=out.tcp.dtype, device=out.tcp.device).expand(k, n)[..., None]
        a = arg_vector(args, self.layout, k, out.tcp)
        glob = torch.cat((a, torch.log(out.duration.reshape(-1, 1).expand(k, 1).clamp_min(1e-6)),
                          _logit(out.success.reshape(-1, 1).expand(k, 1))), -1)
        return torch.cat((pos, out.wrench.reshape(k, n, 6), phase, glob[:, None].expand(k, n, glob.shape[-1])), -1)

    def corrections(self, feats: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(dpos (K, N, 3) m, dwrench (K, N, 6) N, dlogduration (K,), dsuccess_logit (K,))."""
        x = ((feats - self.feat_mean) / self.feat_std).to(self.feat_mean.dtype)
        hseq, _ = self.gru(x)
        step = self.step_head(hseq)
        seq = self.seq_head(hseq.mean(1))
        dpos = step[..., :3] * float(self.config.get("pos_scale", 1e-3))
        dw = step[..., 3:] * float(self.config.get("wrench_scale", 1.0))
        return dpos, dw, seq[:, 0], seq[:, 1]

    def forward(self, out: SkillOutput, args: Mapping[str, Any], state: RobotState | None = None) -> SkillOutput:
        feats = self.features(out, args)
        dpos, dw, dd, ds = (c.to(out.tcp.dtype) for c in self.corrections(feats))
        tcp = out.tcp.clone()
        tcp[..., :3, 3] = tcp[..., :3, 3] + dpos
        return out.with_(tcp=tcp, wrench=out.wrench + dw, duration=out.duration * torch.exp(dd),
                         success=torch.sigmoid(_logit(out.success) + ds))


def save_model(model: ResidualModel, path: str | Path) -> None:
    torch.save({"format": FORMAT, "config": model.config, "state_dict": model.state_dict()}, str(path))


def load_model(path: str | Path) -> ResidualModel:
    try:
        blob = torch.load(str(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such residual model file") from None
    except Exception as exc:  # a torch or pickle error: not a model file
        raise ConfigError(f"{path}: not a spidp residual model ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ConfigError(f"{path}: not a spidp residual model (format {FORMAT!r} expected)")
    model = ResidualModel(blob["config"])
    model.load_state_dict(blob["state_dict"])
    model.eval()
    return model


def load_residuals(config, skills: Mapping[str, Any]) -> None:
    """Attach the models named by ``[skills.residual]`` (``SpiralSearch = "models/spiral.pt"``,
    paths relative to the config file) to the skills of ``skills`` (statement name -> skill);
    a mistake is an error at its line of the config."""
    if config is None:
        return
    table = config.section("skills").get("residual", {})
    if not isinstance(table, dict):
        raise config.error("[skills.residual] must be a table of SKILL = \"model file\"", "skills", "residual")
    for name, file in table.items():
        if name not in skills:
            raise config.error(f"[skills.residual]: unknown skill {name!r}", "skills", "residual", name,
                               notes=[f"skills: {', '.join(sorted(skills))}"])
        if not isinstance(file, str):
            raise config.error(f"[skills.residual] {name}: the model file must be a string",
                               "skills", "residual", name)
        try:
            model = load_model(config.folder() / file)
        except ConfigError as err:
            raise config.error(f"[skills.residual] {name}: {err.message}", "skills", "residual", name) from None
        if model.config.get("skill") not in (None, name):
            raise config.error(f"[skills.residual] {name}: {file} was trained for {model.config.get('skill')}",
                               "skills", "residual", name)
        skills[name].residual = model


# ---------------------------------------------------------------- prediction errors
def eos_probability(duration: Tensor, horizon: float, steps: int = EOS_STEPS) -> Tensor:
    """(K, steps) probability that the statement has ended at each time of the grid over [0, horizon]."""
    t = torch.linspace(0.0, horizon, steps, dtype=duration.dtype, device=duration.device)
    return torch.sigmoid((t[None] - duration[:, None]) / (horizon / steps))


@dataclass
class Batch:
    feats: Tensor      # (B, N, F)
    prior_pos: Tensor  # (B, N, 3) relative to the start
    prior_w: Tensor    # (B, N, 6)
    prior_d: Tensor    # (B,)
    prior_s: Tensor    # (B,)
    pos: Tensor        # (B, N, 3) recorded, relative to the start
    wrench: Tensor     # (B, N, 6)
    duration: Tensor   # (B,)
    success: Tensor    # (B,)
    extra: dict = field(default_factory=dict)


def make_batch(model: ResidualModel, samples: list[Sample]) -> Batch:
    def cat(fn):
        return torch.cat([fn(s) for s in samples], 0)
    t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    return Batch(cat(lambda s: model.features(s.prior, s.args)),
                 cat(lambda s: s.prior.tcp[..., :3, 3] - t(s.start)),
                 cat(lambda s: s.prior.wrench), cat(lambda s: s.prior.duration.reshape(1)),
                 cat(lambda s: s.prior.success.reshape(1)),
                 torch.stack([t(s.pos - s.start) for s in samples]), torch.stack([t(s.wrench) for s in samples]),
                 t([s.duration for s in samples]), t([s.success for s in samples]))


def _bce(p: Tensor, y: Tensor) -> Tensor:
    p = p.clamp(1e-6, 1 - 1e-6)
    return -(y * torch.log(p) + (1 - y) * torch.log1p(-p)).mean()


def errors(b: Batch, horizon: float, model: ResidualModel | None = None) -> dict[str, Tensor]:
    """Prediction errors of the prior (``model`` None) or prior + residual on a batch:
    pos_mse_mm2, wrench_mse_N2, traj_mse (their sum in mm^2 + N^2), eos_bce, success_bce."""
    pos, w, d, s = b.prior_pos, b.prior_w, b.prior_d, b.prior_s
    if model is not None:
        dpos, dw, dd, ds = model.corrections(b.feats)
        pos, w, d, s = pos + dpos, w + dw, d * torch.exp(dd), torch.sigmoid(_logit(s) + ds)
    pos_mse = (((pos - b.pos) * 1000.0) ** 2).sum(-1).mean()
    w_mse = ((w - b.wrench) ** 2).sum(-1).mean()
    labels = (torch.linspace(0.0, horizon, EOS_STEPS, dtype=d.dtype)[None] >= b.duration[:, None]).to(d.dtype)
    return {"pos_mse_mm2": pos_mse, "wrench_mse_N2": w_mse, "traj_mse": pos_mse + w_mse,
            "eos_bce": _bce(eos_probability(d, horizon), labels), "success_bce": _bce(s, b.success)}
