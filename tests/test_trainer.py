"""The trainer: whitening, loss, hints, refinement, the two-hills toy, training, resume, evaluation."""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from generator.render.context import RenderContext
from trainer.errors import TrainerError
from trainer.infer.hints import HintNoise, RefineConfig, noisy_hints, refine
from trainer.nets.loss import PoseLoss
from trainer.nets.models import ModelConfig, PoseNet, mlp
from trainer.nets.whitening import Whitening, targets


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.normal(size=(n, 2)) @ np.array([[300.0, 0.0], [120.0, 50.0]]) + [500000.0, 5000000.0]
    z = rng.uniform(2000, 3000, size=(n, 1))
    yaw = rng.uniform(-math.pi, math.pi, size=(n, 1))
    return np.hstack([xy, z, yaw])


def test_whitening_is_blockwise_pca() -> None:
    p = _poses(20000)
    w = Whitening.fit(p)
    t = targets(torch.from_numpy(p))
    tw = w.whiten(t)
    cov = np.cov(tw.numpy(), rowvar=False)
    assert np.allclose(tw.numpy().mean(axis=0), 0, atol=1e-9)
    for block in (
        [0, 1],
        [2],
        [3, 4],
    ):  # each block exactly white; across blocks only sampling noise
        assert np.allclose(cov[np.ix_(block, block)], np.eye(len(block)), atol=1e-6)
    assert np.abs(cov - np.eye(5)).max() < 0.03
    assert np.allclose(w.dewhiten64(tw).numpy(), t.numpy(), atol=1e-6)
    # the matrix is block-diagonal: (x, y), z, (cos, sin)
    m = w.w.numpy()
    assert np.all(m[np.ix_([0, 1], [2, 3, 4])] == 0) and np.all(m[2, [0, 1, 3, 4]] == 0)
    # the altitude block by hand: 1 / std of a uniform 2000..3000
    assert abs(m[2, 2]) == pytest.approx(1 / (1000 / math.sqrt(12)), rel=0.02)
    with pytest.raises(ValueError, match="at least 10000 poses"):
        Whitening.fit(p[:500])


def test_to_poses_inverts_the_whitened_targets() -> None:
    rng = np.random.default_rng(3)
    poses = np.column_stack(
        [rng.uniform(5e5, 5.4e5, 20_000), rng.uniform(5e6, 5.04e6, 20_000),
         rng.uniform(2000, 3000, 20_000), rng.uniform(-math.pi, math.pi, 20_000)]
    )  # fmt: skip
    w = Whitening.fit(poses)
    back = w.to_poses(w.whiten(targets(torch.from_numpy(poses))))
    assert np.allclose(back[:, :3], poses[:, :3], atol=1e-6)
    assert np.allclose(back[:, 3], poses[:, 3], atol=1e-9)
    assert (back[:, 3] >= -math.pi).all() and (back[:, 3] < math.pi).all()
    # a network's (cos, sin) is no unit vector: the heading is its angle all the same
    t = w.dewhiten64(torch.zeros(1, 5)).numpy()
    t[0, 3:] = [0.0, 3.0]  # pointing east, three times too long
    assert w.to_poses(w.whiten(torch.from_numpy(t)))[0, 3] == pytest.approx(math.pi / 2)


def test_loss_matches_hand_computed_values() -> None:
    w = Whitening()  # identity: whitened = metric targets
    loss = PoseLoss(w, in_metres=True)
    with torch.no_grad():
        loss.s_x.fill_(0.0)
        loss.s_z.fill_(math.log(2.0))
        loss.s_q.fill_(0.0)
    poses = torch.tensor(
        [[0.0, 0.0, 100.0, 0.0], [10.0, 10.0, 200.0, math.pi / 2]], dtype=torch.float64
    )
    pred = torch.tensor([[3.0, 4.0, 110.0, 1.0, 0.0], [10.0, 10.0, 180.0, 0.0, 0.0]])
    total, parts = loss(pred, poses, w)
    # planar: 5 and 0 -> 2.5; altitude: 10 and 20 -> 15, weighted by exp(-log 2) = 1/2, plus log 2;
    # heading: 0 and |(0, 0) - (0, 1)| = 1 -> 0.5
    assert parts["l_x"] == pytest.approx(2.5) and parts["l_z"] == pytest.approx(15.0)
    assert parts["l_q"] == pytest.approx(0.5)
    assert float(total.detach()) == pytest.approx(2.5 + 7.5 + math.log(2.0) + 0.5, rel=1e-6)


def test_loss_starts_balanced_in_metres() -> None:
    w = Whitening.fit(_poses(20000))
    loss = PoseLoss(w)
    sx, _ = w.position_scale()
    assert loss.s_x.item() == pytest.approx(math.log(sx), rel=1e-6) and 5 < loss.s_x.item() < 7
    assert loss.s_z.item() == pytest.approx(math.log(1000 / math.sqrt(12)), rel=0.02)
    assert PoseLoss(w, in_metres=False).s_x.item() == 0.0


def test_hint_noise_has_the_stated_spread() -> None:
    gen = torch.Generator().manual_seed(0)
    zero = torch.zeros(40000, 5)
    h = noisy_hints(HintNoise(), zero, gen)
    assert np.allclose(h.std(dim=0).numpy(), [0.2, 0.2, 0.2, 0.5, 0.5], rtol=0.03)
    assert np.allclose(h.mean(dim=0).numpy(), 0, atol=0.01)
    mixed = noisy_hints(HintNoise(hint_mixture=(1.0, 5.0)), zero, gen)
    expected = np.array([0.2, 0.2, 0.2, 0.5, 0.5]) * math.sqrt((1 + 25) / 2)
    assert np.allclose(mixed.std(dim=0).numpy(), expected, rtol=0.04)


class Counting(nn.Module):
    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner, self.calls = inner, 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.inner(x)


def test_refinement_computes_the_embedding_once() -> None:
    from trainer.infer.evaluate import evaluate

    torch.manual_seed(0)
    model = PoseNet(
        ModelConfig(kind="hinted_residual", backbone="small", hidden=(32,)),
        Whitening.fit(_poses(10000)),
    )
    model.backbone = Counting(model.backbone)
    images = torch.randint(0, 256, (10, 32, 32, 3), dtype=torch.uint8)
    r = evaluate(model, images, _poses(10, seed=1), RefineConfig(max_iter=20, tol=0.0, hints=3))
    assert model.backbone.calls == 1  # one batch of images, however many iterations and hints
    assert len(r.per_iteration) == 21 and r.predictions.shape == (30, 5)
    # each prediction row sits beside its own image's true pose, hints included
    assert np.array_equal(r.truth, np.concatenate([_poses(10, seed=1)] * 3))


def test_two_hills_toy() -> None:
    """Two identical landmarks at 3 and 7: the maximum-likelihood baseline predicts the midpoint,
    the hinted residual network converges to the landmark its hint is near."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)

    def world(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        x = rng.uniform(1.0, 9.0, n)
        d = x - np.where(x < 5.0, 3.0, 7.0)  # what the "camera" sees: the offset to a landmark
        poses = np.stack([x, np.zeros(n), np.full(n, 100.0), np.zeros(n)], axis=1)
        return torch.tensor(d[:, None], dtype=torch.float32), torch.from_numpy(poses)

    w = Whitening.fit(world(10000)[1].numpy())

    def trained(kind: str) -> PoseNet:
        model = PoseNet(ModelConfig(kind=kind, backbone="small", hidden=(64, 64)), w)  # type: ignore[arg-type]
        model.backbone = nn.Identity()
        model.head = mlp([1 + (5 if model.cfg.hinted else 0), 64, 64, 5])
        opt = torch.optim.Adam(model.head.parameters(), lr=3e-3)
        gen = torch.Generator().manual_seed(1)
        for _ in range(1500):
            obs, poses = world(256)
            tw = w.whiten(targets(poses)).float()
            hint = noisy_hints(HintNoise(), tw, gen) if model.cfg.hinted else None
            loss = ((model.predict(obs, hint) - tw) ** 2).mean()  # maximum likelihood, Gaussian
            opt.zero_grad()
            loss.backward()
            opt.step()
        return model.eval()

    def x_of(tw: torch.Tensor) -> float:
        return float(w.dewhiten64(tw)[0, 0])

    obs = torch.zeros(1, 1)  # standing right over a landmark: which one?
    base = trained("posenet2")
    with torch.no_grad():
        assert abs(x_of(base.predict(obs)) - 5.0) < 0.4
    hinted = trained("hinted_residual")

    def hint_at(x: float) -> torch.Tensor:
        return w.whiten(targets(torch.tensor([[x, 0.0, 100.0, 0.0]], dtype=torch.float64))).float()

    for start, landmark in ((2.4, 3.0), (3.6, 3.0), (6.4, 7.0), (7.7, 7.0)):
        r = refine(hinted, obs, hint_at(start), tol=1e-4, max_iter=50)
        assert abs(x_of(r.final) - landmark) < 0.3, (start, x_of(r.final))


# -- training on the fake tile, through the generator wired in-process ---------------------------


@pytest.fixture
def fake_source(fake_tile: Path, tmp_path: Path):  # type: ignore[no-untyped-def]
    from generator.scenes.cache import SceneCache
    from generator.scenes.regions import build_region
    from generator.scenes.sources import SceneSource
    from generator.serve.batches import BatchMaker, batch_seeds
    from protocols import Batch, Camera, decode_batch, encode_batch

    region = build_region(
        "fake", [SceneSource(fake_tile, scene_id="fake")], cache=SceneCache(tmp_path / "c")
    )
    maker = BatchMaker(
        region, RenderContext(Camera(width=32, height=32), (120.0, 200.0)), split=None
    )

    def make(i: int) -> Batch:
        buf = np.empty((16, 32, 32, 3), np.uint8)
        header, poses = maker.batch(
            batch_seeds(0, "local", i, 16), buf, replica="local", sequence=i
        )
        return decode_batch([bytes(p) for p in encode_batch(header, buf, poses)])

    return region, make


def _cfg(steps: int, **kw: object):  # type: ignore[no-untyped-def]
    from trainer.train import TrainConfig

    return TrainConfig(
        model=ModelConfig(kind="hinted_residual", backbone="small", hidden=(64,)),
        steps=steps,
        lr=1e-3,
        whitening_poses=2000,
        eval_every=0,
        log_every=1,
        **kw,  # type: ignore[arg-type]
    )


def test_cpu_smoke_training_lowers_the_loss(fake_source, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from trainer.data.stream import LocalSource
    from trainer.train import Trainer

    _, make = fake_source
    # the fake tile's colours are gradients, so position can be read off a crop: PoseNet2 learns fast
    # float32: a bound that holds on every CPU (emulated bfloat16 learns differently)
    cfg = _cfg(150, checkpoint_every=1000, precision="float32").model_copy(
        update={"model": ModelConfig(kind="posenet2", backbone="small", hidden=(64,))}
    )
    rows = Trainer(cfg, LocalSource(make), tmp_path / "run").train()
    first, last = rows[:10], rows[-10:]
    assert np.mean([r["loss"] for r in last]) < np.mean([r["loss"] for r in first]) - 0.3
    assert np.mean([r["l_x"] for r in last]) < 0.7 * np.mean([r["l_x"] for r in first])
    assert (tmp_path / "run" / "checkpoint.pt").exists() and (
        tmp_path / "run" / "train_log.csv"
    ).exists()


def test_bfloat16_on_a_cpu_autocasts_keeps_the_output_in_float32_and_is_recorded(
    fake_source, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:  # type: ignore[no-untyped-def]
    """--precision bfloat16 autocasts the step on a CPU too; the head's last layer and the
    Hinted Residual's sum with the hint stay float32 (bfloat16 would round a whitened 2.0 to
    steps of 1/64), and the checkpoint records the setting, so a resume keeps it. No loss
    bound: how well emulated bfloat16 kernels learn in 150 steps depends on the CPU (the
    float32 learning check is test_cpu_smoke_training_lowers_the_loss)."""
    from trainer.data.stream import LocalSource
    from trainer.nets.models import PoseNet
    from trainer.train import Trainer

    model = PoseNet(ModelConfig(kind="hinted_residual", backbone="small", hidden=(64,)))
    emb = torch.randn(4, model.emb_dim)
    hint = torch.full((4, 5), 2.0 + 1 / 512)  # no bfloat16 holds this value
    with torch.no_grad():
        model.head[-1].weight.zero_()  # the head adds nothing: the answer is the hint itself
        model.head[-1].bias.zero_()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model.predict(emb, hint)
            assert model.head[:-1](torch.cat([emb, hint], 1)).dtype == torch.bfloat16
            assert model.backbone(torch.zeros(2, 3, 32, 32)).dtype == torch.bfloat16
    assert out.dtype == torch.float32 and torch.equal(out, hint)

    _, make = fake_source
    cfg = _cfg(3, checkpoint_every=1000, precision="bfloat16").model_copy(
        update={"model": ModelConfig(kind="posenet2", backbone="small", hidden=(64,))}
    )
    trainer = Trainer(cfg, LocalSource(make), tmp_path / "run")
    assert trainer.bf16
    # the tests run as on a CPU without bfloat16 units (conftest): the cost is measured, said
    assert "where it is emulated" in caplog.text and "as long as in float32" in caplog.text
    seen: list[torch.dtype] = []
    hook = trainer.model.backbone.register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    rows = trainer.train()
    hook.remove()
    assert seen and set(seen) == {torch.bfloat16}  # the step really ran under the autocast
    assert len(rows) == 3 and all(np.isfinite(r["loss"]) for r in rows)
    assert all(p.dtype == torch.float32 for p in trainer.model.parameters())  # master weights
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert state["config"]["precision"] == "bfloat16"
    resumed = Trainer(cfg.model_copy(update={"steps": 4}), LocalSource(make), tmp_path / "run")
    assert resumed.step == 3 and resumed.bf16
    with pytest.raises(TrainerError, match="precision"):  # another precision must be asked for
        Trainer(
            cfg.model_copy(update={"steps": 4, "precision": "float32"}),
            LocalSource(make),
            tmp_path / "run",
        )
    auto = Trainer(_cfg(1), LocalSource(make), tmp_path / "fp32")
    assert not auto.bf16  # auto where bfloat16 is emulated
    auto.train()
    # a checkpoint written before the setting existed resumes: it trained at the default
    path = tmp_path / "fp32" / "checkpoint.pt"
    state = torch.load(path, weights_only=True)
    del state["config"]["precision"]
    torch.save(state, path)
    assert Trainer(_cfg(2), LocalSource(make), tmp_path / "fp32").step == 1


@pytest.mark.parametrize(
    ("amx", "avx512_bf16", "native"),
    [(False, False, False), (True, False, True), (False, True, True), (True, True, True)],
)
def test_auto_precision_picks_bfloat16_only_where_the_cpu_has_it(
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
    amx: bool,
    avx512_bf16: bool,
    native: bool,
) -> None:
    """A CPU without AMX or AVX512-BF16 (simulated) trains float32 under auto, and the log says
    why; one with either trains bfloat16. Explicit settings are honoured either way."""
    import logging

    import trainer.nets.precision as precision

    monkeypatch.delenv(precision.OVERRIDE)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    precision.native_bfloat16.cache_clear()
    try:
        with caplog.at_level(logging.INFO, "hinted.precision"):
            assert precision.use_bfloat16("auto", torch.device("cpu")) is native
        assert ("bfloat16 autocast" if native else "float32 (this CPU has neither") in caplog.text
        assert precision.use_bfloat16("float32", torch.device("cpu")) is False
        assert precision.use_bfloat16("bfloat16", torch.device("cpu")) is True
        assert ("where it is emulated" in caplog.text) is not native
        # the cpuinfo flags where PyTorch has no check of its own
        monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported")
        flags = [
            "fpu",
            "avx2",
            *(["amx_bf16"] if amx else []),
            *(["avx512_bf16"] if avx512_bf16 else []),
        ]
        monkeypatch.setattr(precision, "_cpu_flags", lambda: set(flags))
        precision.native_bfloat16.cache_clear()
        assert precision.native_bfloat16("cpu")[0] is native
        # the override, for a machine the check misjudges
        monkeypatch.setenv(precision.OVERRIDE, "1" if not native else "0")
        precision.native_bfloat16.cache_clear()
        assert precision.native_bfloat16("cpu") == (
            not native,
            f"{precision.OVERRIDE}={int(not native)}",
        )
    finally:
        precision.native_bfloat16.cache_clear()


def test_resume_gives_identical_parameters_and_the_same_next_batch(
    fake_source, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    from trainer.data.stream import LocalSource
    from trainer.train import Trainer

    _, make = fake_source
    straight = Trainer(_cfg(6, checkpoint_every=3), LocalSource(make), tmp_path / "a")
    straight.train()
    first = Trainer(_cfg(3, checkpoint_every=3), LocalSource(make), tmp_path / "b")
    first.train()  # "killed" after step 3: only the checkpoint survives
    src = LocalSource(make)
    resumed = Trainer(_cfg(6, checkpoint_every=3), src, tmp_path / "b")
    assert resumed.step == 3 and src.position == first.source.position  # type: ignore[union-attr]
    nxt = src.make(src.position)
    assert np.array_equal(nxt.images, make(first.source.position).images)  # type: ignore[union-attr]
    resumed.train()
    for (k, a), (_, b) in zip(
        straight.model.state_dict().items(), resumed.model.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), k
    assert straight.loss.s_x.item() == resumed.loss.s_x.item()


def test_hinted_eval_on_a_checkpoint(
    fake_source, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # type: ignore[no-untyped-def]
    from generator.serve.stream import RenderServer, SocketOptions
    from orchestration.train_cli import eval_main
    from protocols import Camera, Split
    from trainer.data.stream import LocalSource
    from trainer.train import Trainer

    region, make = fake_source
    threads = torch.get_num_threads()
    Trainer(_cfg(5, checkpoint_every=5), LocalSource(make), tmp_path / "run").train()
    # the fake region's one scene serves as its test split
    object.__setattr__(
        region.scenes[0],
        "descriptor",
        region.scenes[0].descriptor.model_copy(update={"split": Split.test}),
    )
    srv = RenderServer(
        region,
        RenderContext(Camera(width=32, height=32), (120.0, 200.0)),
        SocketOptions("tcp://127.0.0.1:*", bind=True),
    )
    stop, ready = threading.Event(), threading.Event()
    t = threading.Thread(target=srv.run, args=(stop, ready), daemon=True)
    t.start()
    assert ready.wait(10)
    try:
        out = tmp_path / "eval"
        rc = eval_main(
            [
                str(tmp_path / "run" / "checkpoint.pt"),
                "--eval-address",
                srv.endpoint,
                "--eval-count",
                "24",
                "--max-iter",
                "5",
                "--threads",
                "1",
                "--out",
                str(out),
            ]
        )
        assert rc == 0 and torch.get_num_threads() == 1
        text = capsys.readouterr().out
        assert "mean pose (trivial)" in text and "hinted_residual" in text
        assert (out / "results.json").exists() and (out / "median_vs_iteration.png").exists()
        # one schema with hinted-experiment's: the mean pose's rows, then the model's
        from trainer.infer.predictions import FIELDS, read_predictions

        assert (out / "predictions.csv").read_text().splitlines()[0] == ",".join(FIELDS)
        rows = read_predictions(out / "predictions.csv")
        assert len(rows) == 2 * 24 and rows[0]["model"] == "mean pose (trivial)"
        assert {r["scene"] for r in rows} <= {s.id for s in region.split(Split.test)}
        assert "hinted_residual" in rows[-1]["model"] and rows[-1]["start"] == "normal"
        # the first rows' refinement paths, for the viewer: from the first hint to the answer
        import json

        paths = json.loads((out / "trajectories.json").read_text())["models"]
        (name,) = [m for m in paths if "hinted_residual" in m]
        assert len(paths[name]) == 24
        p = paths[name]["0"]
        assert 2 <= len(p) <= 6 and p[-1][0] == pytest.approx(float(rows[24]["pred_x"]), abs=0.01)
    finally:
        torch.set_num_threads(threads)
        stop.set()
        t.join(10)
    assert (
        eval_main(
            [
                str(tmp_path / "missing.pt"),
                "--eval-address",
                "tcp://127.0.0.1:9",
                "--eval-count",
                "0",
            ]
        )
        == 1
    )


def test_a_checkpoint_that_would_run_code_is_refused(tmp_path: Path) -> None:
    from trainer.errors import CheckpointError
    from trainer.nets.checkpoint import load_checkpoint

    class Payload:
        def __reduce__(self) -> tuple[object, tuple[str]]:
            return (print, ("pwned",))

    path = tmp_path / "checkpoint.pt"
    torch.save({"format": 1, "step": 1, "x": Payload()}, path)
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(path)


def test_the_dataset_adapter_feeds_a_loop_of_ones_own(fake_source) -> None:  # type: ignore[no-untyped-def]
    from torch.utils.data import DataLoader

    from trainer.data.stream import BatchDataset, BatchSource, LocalSource

    _, make = fake_source
    source = LocalSource(make)
    assert isinstance(source, BatchSource)
    got = list(DataLoader(BatchDataset(source, steps=3), batch_size=None))
    assert len(got) == 3 and source.position == 3
    images, poses = got[0]
    assert images.dtype == torch.uint8 and images.ndim == 4 and poses.shape == (len(images), 4)
    with pytest.raises(Exception, match="num_workers=0"):
        list(DataLoader(BatchDataset(LocalSource(make), steps=1), batch_size=None, num_workers=1))


def test_hinted_eval_stops_at_once_when_its_local_render_server_dies(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import time

    from orchestration.train_cli import eval_main

    ckpt = tmp_path / "checkpoint.pt"
    ckpt.write_bytes(b"not read: the evaluation set comes first")
    t = time.monotonic()
    rc = eval_main([str(ckpt), "--generators", "1", "--generator-arg=--no-such-setting=1",
                    "--eval-address", "tcp://127.0.0.1:9", "--timeout", "120"])  # fmt: skip
    assert rc == 1 and time.monotonic() - t < 60  # not the 120 s timeout
    assert "the local render server exited" in capsys.readouterr().err


def test_pretrained_weights_that_cannot_be_fetched_get_a_clear_message(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import urllib.error

    import torchvision

    from trainer.errors import WeightsError
    from trainer.nets.models import make_backbone

    def offline(*a: object, **k: object) -> None:
        raise urllib.error.URLError("no network")

    monkeypatch.setattr(torchvision.models._api.WeightsEnum, "get_state_dict", offline)
    with pytest.raises(
        WeightsError, match=r"could not fetch the ImageNet weights of googlenet .*--weights FILE"
    ):
        make_backbone("googlenet", pretrained=True)
    # a local file works instead, and a wrong one is named
    net, dim = make_backbone("resnet18")
    torch.save(net.state_dict(), tmp_path / "r18.pt")
    loaded, _ = make_backbone("resnet18", weights_file=tmp_path / "r18.pt")
    assert dim == 512 and torch.equal(
        loaded.state_dict()["conv1.weight"], net.state_dict()["conv1.weight"]
    )
    torch.save({"x": torch.zeros(1)}, tmp_path / "bad.pt")
    with pytest.raises(WeightsError, match=r"bad\.pt: not resnet18 weights"):
        make_backbone("resnet18", weights_file=tmp_path / "bad.pt")


def test_googlenet_backbone_gives_the_1024_d_embedding_with_transform_input_off() -> None:
    from trainer.nets.models import make_backbone

    net, dim = make_backbone("googlenet")
    assert dim == 1024 and net.transform_input is False and net.aux1 is None
    net.eval()
    with torch.no_grad():
        assert net(torch.zeros(2, 3, 96, 96)).shape == (2, 1024)


def test_the_table_stays_aligned_whatever_the_names() -> None:
    from trainer.infer.evaluate import EvalResult, table

    med = {"lateral_m": 11314.2, "heading_deg": 84.61, "altitude_m": 312.0}
    results = [
        EvalResult(name, med, [], it, wall, np.zeros((0, 5)), np.zeros((0, 4)))
        for name, it, wall in [
            ("mean pose", 0.0, 0.0),
            ("hinted_residual (hinted_residual, step 1931)", 12.5, 3.25),
            ("posenet2 (pn, step 2554)", 1.0, 0.5),
        ]
    ]
    rows = table(results).splitlines()
    assert len({len(r) for r in rows}) == 1, rows  # every row as wide as the header
    for col in ("lateral", "heading", "altitude", "iters", "wall s"):
        end = rows[0].index(col) + len(col)
        assert all(r[end - 1] != " " and (end == len(r) or r[end] == " ") for r in rows), col


def test_without_torchvision_the_small_cnn_trains_and_the_other_backbones_say_why(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A CPU-only torch with no torchvision build for it (the CPU trainer image here): the small
    CNN needs none; googlenet and the resnets name what is missing and the way out."""
    import sys

    from trainer.errors import BackboneUnavailableError
    from trainer.nets.models import make_backbone

    monkeypatch.setitem(sys.modules, "torchvision", None)  # import torchvision raises
    net, dim = make_backbone("small", pretrained=False)
    assert net(torch.zeros(1, 3, 64, 64)).shape == (1, dim)
    assert dim > 0
    for name in ("googlenet", "resnet18"):
        with pytest.raises(
            BackboneUnavailableError,
            match=rf"--backbone {name} needs torchvision.*--backbone small",
        ):
            make_backbone(name, pretrained=False)


class _Terminal:
    """A stream that says it is a terminal, keeping what was written (tqdm's bar)."""

    def __init__(self) -> None:
        self.text = ""

    def write(self, s: str) -> int:
        self.text += s
        return len(s)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("limit", ["steps", "minutes"])
def test_the_progress_bar_shows_what_is_left_the_rate_and_the_loss(
    fake_source, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, limit: str
) -> None:  # type: ignore[no-untyped-def]
    """On a terminal one bar per model: steps of the total, or for a run limited by minutes the
    seconds of its budget (never 'step 350/100000000'), with the step, images/s and loss."""
    import re
    import sys

    from trainer.data.stream import LocalSource
    from trainer.train import Trainer

    _, make = fake_source
    term = _Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    cfg = _cfg(12, checkpoint_every=1000)
    if limit == "minutes":
        cfg = cfg.model_copy(update={"steps": 100_000_000, "max_minutes": 0.05})
    Trainer(cfg, LocalSource(make), tmp_path / "run").train()
    last = re.split(r"[\r\n]", term.text.strip())[-1]
    assert last.startswith("hinted_residual: ")
    assert re.search(r", \d+ images/s, loss -?\d", last), last
    assert "100000000" not in term.text
    if limit == "steps":
        assert re.search(r"\| 12/12 \[", last), last
    else:  # 3 s of budget: the bar's total is seconds, full at the end
        assert re.search(r"100%\|.*\| 00:0\d<00:00, step \d+, ", last), last
