"""The Gaussians as trainable tensors, their initialisation, and densification that keeps the optimizer aligned.

Every per-Gaussian tensor lives in `Gaussians.params` with its own Adam, so a clone, split or prune is
one index/cat applied to each parameter and to each of its optimizer moments alike.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree

from fruitsplat.backends.splat.config import DensifyConfig, LearningRates
from fruitsplat.backends.splat.rasterize import quat_to_rotmat
from fruitsplat.backends.splat.sh import n_coeffs, rgb_to_sh0

PARAMS = ("means", "quats", "log_scales", "opacity_logits", "sh0", "sh_rest", "fruit_logits")


class Gaussians:
    """N Gaussians: means (N, 3), quats (N, 4) wxyz, log_scales (N, 3), opacity_logits (N,),
    sh0 (N, 1, 3), sh_rest (N, K-1, 3), fruit_logits (N,)."""

    def __init__(self, params: dict[str, torch.Tensor]):
        self.params = {k: torch.nn.Parameter(params[k].contiguous()) for k in PARAMS}
        self.optimizers: dict[str, torch.optim.Adam] = {}

    def __len__(self) -> int:
        return len(self.params["means"])

    # --- derived quantities -------------------------------------------------------------------------
    @property
    def means(self) -> torch.Tensor:
        return self.params["means"]

    @property
    def scales(self) -> torch.Tensor:
        return torch.exp(self.params["log_scales"])

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.params["opacity_logits"])

    @property
    def fruit_prob(self) -> torch.Tensor:
        return torch.sigmoid(self.params["fruit_logits"])

    @property
    def sh(self) -> torch.Tensor:
        return torch.cat([self.params["sh0"], self.params["sh_rest"]], 1)

    # --- optimisation -------------------------------------------------------------------------------
    def make_optimizers(self, lr: LearningRates, scene_scale: float) -> None:
        rates = {"means": lr.means * scene_scale, "quats": lr.quats, "log_scales": lr.scales,
                 "opacity_logits": lr.opacities, "sh0": lr.sh0, "sh_rest": lr.sh_rest, "fruit_logits": lr.fruit}
        # eps 1e-15 as in 3DGS: the gradients of a mean over 10⁴–10⁵ pixels are tiny
        self.optimizers = {k: torch.optim.Adam([self.params[k]], lr=rates[k], eps=1e-15) for k in PARAMS}

    def zero_grad(self) -> None:
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)

    def step(self) -> None:
        for opt in self.optimizers.values():
            opt.step()

    def _replace(self, fn, state_fn=None) -> None:
        """Apply fn (tensor (N, ...), name -> tensor (N', ...)) to every parameter, and state_fn (default fn)
        to its Adam moments, keeping each optimizer pointed at the new parameter."""
        state_fn = state_fn or fn
        for k in PARAMS:
            old = self.params[k]
            new = torch.nn.Parameter(fn(old.detach(), k).contiguous())
            self.params[k] = new
            opt = self.optimizers.get(k)
            if opt is None:
                continue
            state = opt.state.pop(old, None)
            opt.param_groups[0]["params"] = [new]
            if state:
                for name in ("exp_avg", "exp_avg_sq"):
                    state[name] = state_fn(state[name], k).contiguous()
                opt.state[new] = state

    def keep(self, mask: torch.Tensor) -> None:
        """Drop the Gaussians where mask (N,) is False."""
        idx = torch.nonzero(mask).squeeze(1)
        self._replace(lambda t, _: t.index_select(0, idx))

    def append(self, new: dict[str, torch.Tensor]) -> None:
        """Add Gaussians; their optimizer moments start at zero."""
        n_new = len(new["means"])
        self._replace(lambda t, k: torch.cat([t, new[k].to(t)]),
                      lambda t, _: torch.cat([t, t.new_zeros((n_new, *t.shape[1:]))]))

    def state_dict(self, optimizers: bool) -> dict:
        """The parameters on the CPU; with `optimizers`, also the Adam moments."""
        state = {"params": {k: v.detach().cpu() for k, v in self.params.items()}}
        if optimizers:
            state["optimizers"] = {k: o.state_dict() for k, o in self.optimizers.items()}
        return state


INIT_OPACITY = 0.1  # gsplat's starting opacity: faint enough for every Gaussian to get gradient from behind it
INIT_SCALE_NEIGHBOURS = 3  # a new Gaussian's scale is its mean distance to this many nearest neighbours (gsplat's)
LONE_SCALE = 0.01  # model units: the scale of a Gaussian that has no neighbour to take its spacing from
FRUIT_LOGIT_START = -2.0  # sigmoid 0.12: every Gaussian starts as "probably not fruit", the masks say otherwise
FRUIT_LOGIT_NOISE = 0.1  # ... give or take a little, so identical starts do not stay identical
SPLIT_SHRINK = 1.6  # a split Gaussian's two children are this much smaller (3DGS's factor: 0.8 · 2)


# --- initialisation -------------------------------------------------------------------------------
def init_gaussians(points: np.ndarray, colours: np.ndarray, sh_degree: int,
                   generator: torch.Generator) -> Gaussians:
    """Isotropic Gaussians at points (N, 3) with colours (N, 3) in [0, 1]; scale from neighbour spacing."""
    n = len(points)
    k = min(INIT_SCALE_NEIGHBOURS, n - 1)
    if k >= 1:
        dist, _ = cKDTree(points).query(points, k=k + 1)
        spacing = np.maximum(dist[:, 1:].mean(1), 1e-7)
    else:
        spacing = np.full(n, LONE_SCALE)
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1
    logit = math.log(INIT_OPACITY / (1 - INIT_OPACITY))
    return Gaussians({
        "means": torch.from_numpy(points).float(),
        "quats": quats,
        "log_scales": torch.from_numpy(np.log(spacing)).float()[:, None].repeat(1, 3),
        "opacity_logits": torch.full((n,), logit),
        "sh0": rgb_to_sh0(torch.from_numpy(colours).float().clamp(0, 1))[:, None, :],
        "sh_rest": torch.zeros(n, n_coeffs(sh_degree) - 1, 3),
        "fruit_logits": torch.randn(n, generator=generator) * FRUIT_LOGIT_NOISE + FRUIT_LOGIT_START,
    })


def sphere_points(n: int, centre: np.ndarray, radius: float, rng: np.random.Generator) -> np.ndarray:
    """n points uniformly on a sphere, (n, 3)."""
    v = rng.normal(size=(n, 3))
    return centre + radius * v / np.linalg.norm(v, axis=1, keepdims=True)


# --- densification --------------------------------------------------------------------------------
class Densifier:
    """gsplat's default strategy with a hard cap: accumulates screen-space gradients between refinements."""

    def __init__(self, cfg: DensifyConfig, scene_scale: float, total_steps: int):
        self.cfg = cfg
        self.scene_scale = scene_scale
        self.stop = int(cfg.stop_fraction * total_steps)
        self.grad_sum: torch.Tensor | None = None
        self.count: torch.Tensor | None = None
        self.fruit_sum: torch.Tensor | None = None  # signed sum of fruit-logit gradients
        self.fruit_abs: torch.Tensor | None = None  # sum of their sizes
        self.resets = 0
        self.backlog: int | None = None  # contested Gaussians waiting when the cap first bound; None before

    def accumulate(self, g: Gaussians, ids: torch.Tensor, grad2d: torch.Tensor, width: int, height: int,
                   fruit_grad: torch.Tensor | None = None) -> None:
        """grad2d (V, 2) pixel gradients of the visible Gaussians `ids` (V,) in a width × height render;
        fruit_grad (V,) the gradients of their fruit logits."""
        n = len(g)
        if self.grad_sum is None or len(self.grad_sum) != n:
            self.grad_sum, self.count, self.fruit_sum, self.fruit_abs = (
                torch.zeros(n, device=g.means.device) for _ in range(4))
        ndc = grad2d * torch.tensor([width / 2, height / 2], device=grad2d.device, dtype=grad2d.dtype)
        self.grad_sum.index_add_(0, ids, ndc.norm(dim=-1))
        self.count.index_add_(0, ids, torch.ones_like(ids, dtype=self.count.dtype))
        if fruit_grad is not None:
            self.fruit_sum.index_add_(0, ids, fruit_grad)
            self.fruit_abs.index_add_(0, ids, fruit_grad.abs())

    def state_dict(self) -> dict:
        """The gradient sums since the last refinement, the opacity resets so far and the fruit edges that waited
        when the cap first bound: what a resume needs."""
        return {"grad_sum": self.grad_sum, "count": self.count, "fruit_sum": self.fruit_sum,
                "fruit_abs": self.fruit_abs, "resets": self.resets, "backlog": self.backlog}

    def load_state_dict(self, state: dict) -> None:
        self.grad_sum, self.count, self.resets = state["grad_sum"], state["count"], state["resets"]
        blank = None if self.grad_sum is None else torch.zeros_like(self.grad_sum)  # a checkpoint without them
        self.fruit_sum, self.fruit_abs = state.get("fruit_sum", blank), state.get("fruit_abs", blank)
        self.backlog = state.get("backlog")

    def contested(self) -> torch.Tensor:
        """(N,) bool: Gaussians the fruit masks pull both ways, with fruit gradients above the median size."""
        seen = self.count > 0
        if self.fruit_abs is None or self.cfg.fruit_room <= 0 or not bool(seen.any()):
            return torch.zeros_like(seen)
        size = self._fruit_size()
        strong = size > size[seen].median()
        return seen & strong & (self.fruit_sum.abs() < self.cfg.fruit_agreement * self.fruit_abs)

    def _choose(self, avg: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(N,) bool each: the Gaussians to grow for the screen-space gradient and for the fruit, with n Gaussians
        now. The contested ones come first (largest fruit gradients first), up to fruit_room of the room under the
        cap plus the room past it that only they may use; then those above the screen-space threshold (largest
        first) in what is left under the cap. The first call at which the cap binds records the backlog."""
        cfg = self.cfg
        high = (avg > cfg.grad_threshold) & (self.count > 0)
        contested = self.contested() & ~high
        n_contested = int(contested.sum())
        room = max(cfg.max_gaussians - n, 0)  # a clone or a split adds one net Gaussian
        if self.backlog is None and int(high.sum()) + n_contested > room:
            # The cap binds. The fruit edges waiting now (~4 per fruit on apple and mango alike) size the growth
            # past it, so a tree with few fruit costs little more than the cap and a dense one gets more.
            self.backlog = n_contested
        past_cap = cfg.max_gaussians + min(int(cfg.max_gaussians * cfg.fruit_overflow),
                                           int(cfg.overflow_per_edge * (self.backlog or 0)))
        overflow = max(past_cap - max(n, cfg.max_gaussians), 0)
        in_cap = min(n_contested, int(cfg.fruit_room * room))
        n_fruit = min(n_contested, in_cap + overflow)
        screen = high.clone()
        if int(high.sum()) > room - in_cap:
            screen = torch.zeros_like(high)
            screen[torch.topk(torch.where(high, avg, torch.full_like(avg, -1.0)), room - in_cap).indices] = True
        fruit = torch.zeros_like(high)
        if n_fruit:
            size = self._fruit_size()
            fruit[torch.topk(torch.where(contested, size, torch.full_like(size, -1.0)), n_fruit).indices] = True
        return screen, fruit

    def _fruit_size(self) -> torch.Tensor:
        """(N,) mean size of each Gaussian's fruit-logit gradient over the views that saw it."""
        return self.fruit_abs / self.count.clamp_min(1)

    @torch.no_grad()
    def refine(self, g: Gaussians, step: int, generator: torch.Generator) -> dict[str, int]:
        """Clone / split / prune / reset as due at `step`; returns how many of each happened."""
        cfg = self.cfg
        out = {"cloned": 0, "split": 0, "pruned": 0}
        if step < cfg.start or step >= self.stop or step % cfg.every != 0 or self.grad_sum is None:
            return out
        avg = self.grad_sum / self.count.clamp_min(1)
        max_scale = g.scales.max(1).values
        small = max_scale <= cfg.small_scale * self.scene_scale
        screen, fruit = self._choose(avg, len(g))
        # a clone of a contested Gaussian sits where it does and gets the same fruit gradient, so the pair never
        # tells the fruit side of the edge from the other: contested Gaussians are always split
        clone, split = screen & small, (screen & ~small) | fruit
        out["cloned"], out["split"] = int(clone.sum()), int(split.sum())
        if out["cloned"]:
            g.append({k: v.detach()[clone] for k, v in g.params.items()})
        if out["split"]:
            pad = torch.zeros(len(g) - len(split), dtype=torch.bool, device=split.device)
            split = torch.cat([split, pad])
            self._split(g, split, generator)
        prune = g.opacities < cfg.prune_opacity
        if self.resets > 0:
            prune |= g.scales.max(1).values > cfg.prune_scale * self.scene_scale
        out["pruned"] = int(prune.sum())
        if out["pruned"] and out["pruned"] < len(g):
            g.keep(~prune)
        if cfg.reset_every > 0 and step % cfg.reset_every == 0:
            limit = math.log(cfg.reset_opacity / (1 - cfg.reset_opacity))
            g.params["opacity_logits"].data.clamp_(max=limit)
            self.resets += 1
        self.grad_sum = self.count = self.fruit_sum = self.fruit_abs = None
        return out

    @staticmethod
    def _split(g: Gaussians, split: torch.Tensor, generator: torch.Generator) -> None:
        """Each selected Gaussian becomes two, drawn from it, with scales / 1.6 (3DGS); the original is removed."""
        p = {k: v.detach()[split] for k, v in g.params.items()}
        scales = torch.exp(p["log_scales"])
        rot = quat_to_rotmat(p["quats"])
        children = []
        for _ in range(2):
            z = torch.randn(scales.shape, generator=generator).to(scales)
            child = dict(p)
            child["means"] = p["means"] + (rot @ (z * scales).unsqueeze(-1)).squeeze(-1)
            child["log_scales"] = p["log_scales"] - math.log(SPLIT_SHRINK)
            children.append(child)
        g.keep(~split)
        g.append({k: torch.cat([c[k] for c in children]) for k in PARAMS})
