import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fruitsplat.backends.nerf import NerfBackend, NerfConfig, NerfField
from recorders import ListRecorder
from scenes import small_capture

TINY = NerfConfig(density_res=32, color_res=24, fruit_res=16, samples_per_ray=32, rays_per_step=256, steps=100,
                  occupancy_warmup=60, occupancy_every=10, eval_every=0, chunk_rays=1024)


@pytest.fixture(scope="module")
def capture():
    return small_capture(n_views=6, width=32, height=24)


@pytest.fixture(scope="module")
def trained(capture):
    backend = NerfBackend(TINY)
    rec = ListRecorder()
    backend.fit(capture, recorder=rec, progress=False)
    return backend, rec


def test_loss_decreases(trained, capture):
    backend, rec = trained
    loss = rec.values["train/loss"]
    assert np.mean(loss[-20:]) < np.mean(loss[:10])
    # the full-image error on the training views, free of batch noise, falls clearly
    untrained = NerfBackend(dataclasses.replace(TINY, steps=1))
    untrained.fit(capture, progress=False)
    assert backend.evaluate(capture)["psnr"] > untrained.evaluate(capture)["psnr"] + 2.0


def test_semantic_loss_never_reaches_density_or_colour():
    torch.manual_seed(0)
    field = NerfField(TINY, torch.full((3,), -1.0), torch.full((3,), 1.0))
    with torch.no_grad():
        field.density.table.normal_(0, 3)  # some geometry, so weights are not all zero
    o = torch.randn(128, 3)
    o = o / o.norm(dim=1, keepdim=True) * 3
    out = field.render(o, -o / o.norm(dim=1, keepdim=True), None, randomise=True)
    target = (torch.rand(128) > 0.5).float()
    F.binary_cross_entropy_with_logits(out["fruit_logit"], target).backward()
    for name, p in field.named_parameters():
        if name.startswith(("density", "color", "background")):
            assert p.grad is None or torch.count_nonzero(p.grad) == 0, name
    assert torch.count_nonzero(field.fruit.table.grad) > 0
    assert torch.count_nonzero(field.fruit_mlp[0].weight.grad) > 0


def test_query_is_chunk_invariant(trained):
    backend, _ = trained
    pts = torch.rand(5000, 3) * 2 - 1
    whole = backend.field.query(pts)
    backend.field.cfg = dataclasses.replace(backend.field.cfg, chunk_points=777)
    try:
        chunked = backend.field.query(pts)
    finally:
        backend.field.cfg = dataclasses.replace(backend.field.cfg, chunk_points=TINY.chunk_points)
    for a, b in zip(whole, chunked):  # equal up to float rounding of differently sized matmuls
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_save_load_reproduces_renders(trained, capture, tmp_path):
    backend, _ = trained
    path = backend.save(tmp_path / "nerf.pt")
    again = NerfBackend().load(path)
    a, b = backend.render(capture.cameras, 1), again.render(capture.cameras, 1)
    for key in ("rgb", "fruit", "depth", "alpha"):
        np.testing.assert_array_equal(a[key], b[key])


def test_fixed_seed_reproduces_a_short_run(capture):
    cfg = dataclasses.replace(TINY, steps=15)
    a, b = NerfBackend(cfg), NerfBackend(cfg)
    a.fit(capture, progress=False)
    b.fit(capture, progress=False)
    for (name, pa), (_, pb) in zip(a.field.state_dict().items(), b.field.state_dict().items()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0, msg=name)


def test_resume_continues_from_the_checkpoint(capture, tmp_path):
    half = NerfBackend(dataclasses.replace(TINY, steps=10))
    half.fit(capture, progress=False)
    path = half.save(tmp_path / "half.pt")
    resumed = NerfBackend(dataclasses.replace(TINY, steps=20))
    rec = ListRecorder()
    resumed.fit(capture, recorder=rec, resume=path, progress=False)
    assert len(rec.values["train/loss"]) == 10 and resumed.step == 20


@pytest.mark.parametrize("case", ["no_masks", "no_fruit"])
def test_bad_masks_train_rgb_and_warn(capture, case):
    cap = dataclasses.replace(capture, masks=None if case == "no_masks" else np.zeros_like(capture.masks))
    backend = NerfBackend(dataclasses.replace(TINY, steps=20))
    with pytest.warns(UserWarning, match="no fruit masks" if case == "no_masks" else "no fruit pixels"):
        report = backend.fit(cap, progress=False)
    assert np.isfinite(report.final_loss)
    r = backend.render(cap.cameras, 0)
    assert np.isfinite(r["rgb"]).all() and np.isfinite(r["fruit"]).all()


def test_sfm_points_seed_a_solid_start_only_where_they_are():
    cfg = NerfConfig(density_res=16, color_res=8, fruit_res=8, samples_per_ray=32, init_alpha=1e-3)
    field = NerfField(cfg, torch.tensor([-1.0, -1, -1]), torch.tensor([1.0, 1, 1]))
    step = float(torch.tensor([2.0, 2, 2]).norm()) / cfg.samples_per_ray
    point = torch.tensor([[0.2, -0.3, 0.5]])
    far = torch.tensor([[-0.8, 0.8, -0.8]])
    before = field.sigma(field.normalise(far))
    seeded = field.seed_density(point, alpha=0.5, dilate=1)
    assert seeded == 27  # the nearest vertex and its 26 neighbours
    alpha_at = lambda p: float(1 - torch.exp(-field.sigma(field.normalise(p)).detach() * step))  # noqa: E731
    assert alpha_at(point) == pytest.approx(0.5, rel=1e-4)
    assert torch.equal(field.sigma(field.normalise(far)), before)
