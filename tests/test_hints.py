"""Inference-matched training hints and multi-hint answers (issue 13, items 1 and 2)."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from torch import nn

from trainer.infer.hints import (
    HintNoise,
    RefineConfig,
    SelfHints,
    choose,
    first_hints,
    hint_targets,
    hypotheses,
    noisy_hints,
    plan_self_hints,
    refine,
    self_hints,
)
from trainer.nets.models import ModelConfig, PoseNet, mlp
from trainer.nets.whitening import Whitening, targets

HILLS = (3.0, 7.0)


def world(rng: np.random.Generator, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The two-hills toy: the camera sees only its offset to the nearer of two identical
    landmarks, so every view has two true places (x - 3 + 7 and x)."""
    x = rng.uniform(1.0, 9.0, n)
    d = x - np.where(x < 5.0, *HILLS)
    poses = np.stack([x, np.zeros(n), np.full(n, 100.0), np.zeros(n)], axis=1)
    return torch.tensor(d[:, None], dtype=torch.float32), torch.from_numpy(poses)


@functools.cache
def hills_model() -> tuple[PoseNet, Whitening]:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    w = Whitening.fit(world(rng, 10000)[1].numpy())
    model = PoseNet(ModelConfig(kind="hinted_residual", backbone="small", hidden=(64, 64)), w)
    model.backbone = nn.Identity()
    model.head = mlp([6, 64, 64, 5])
    opt = torch.optim.Adam(model.head.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(1)
    for _ in range(1500):
        obs, poses = world(rng, 256)
        tw = w.whiten(targets(poses)).float()
        loss = ((model.predict(obs, noisy_hints(HintNoise(), tw, gen)) - tw) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval(), w


def test_inference_matched_hints_include_the_far_off_ones_inference_meets() -> None:
    model, w = hills_model()
    rng = np.random.default_rng(5)
    obs, poses = world(rng, 4000)
    tw = w.whiten(targets(poses)).float()
    gen = torch.Generator().manual_seed(2)
    noisy = noisy_hints(HintNoise(), tw, gen)
    plan = plan_self_hints(
        SelfHints(hint_self=0.5, hint_self_steps=3), RefineConfig(), w, poses, HintNoise(), gen
    )
    assert plan is not None
    assert 0.45 < plan.mask.float().mean() < 0.55
    assert set(plan.steps.tolist()) == {0, 1, 2, 3}  # k uniform in 0..K
    made = self_hints(model, obs, plan)
    far = (made - tw[plan.mask]).norm(dim=1)
    near = (noisy - tw).norm(dim=1)
    # the paper's hints lie about 0.7 whitened units from the truth (hardly ever beyond 1.6);
    # a unit-normal start (k = 0) some 2.4 away, as at inference, and refined ones on either
    # hill, the wrong one as often as not (measured: 0.69, 2.40, and 54 % beyond 1.6)
    assert float(near.median()) < 0.8 and float((near > 1.6).float().mean()) < 0.02
    at_start = far[plan.steps == 0]
    assert float(at_start.median()) > 1.8 and float(at_start.quantile(0.9)) > 2.5
    assert float((far > 1.6).float().mean()) > 0.3
    # refined self-hints sit near a fixed point of the network: one more pass moves them less
    refined = plan.steps == 3
    h = made[refined] - plan.noise[refined]
    step = (model.predict(obs[plan.mask][refined], h) - h).norm(dim=1)
    start_step = (
        model.predict(obs[plan.mask][refined], plan.start[refined]) - plan.start[refined]
    ).norm(dim=1)
    assert float(step.detach().median()) < 0.5 * float(start_step.detach().median())
    assert (
        plan_self_hints(SelfHints(hint_self=0.0), RefineConfig(), w, poses, HintNoise(), gen)
        is None
    )


def test_training_with_self_hints_runs_and_records_the_option(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from protocols import Batch, BatchHeader, Camera, SampleInfo
    from trainer.data.stream import LocalSource
    from trainer.nets.checkpoint import load_checkpoint
    from trainer.train import TrainConfig, Trainer

    def make(i: int) -> Batch:
        rng = np.random.default_rng(i)
        poses = np.column_stack(
            [rng.uniform(0, 4000, (16, 2)), rng.uniform(300, 400, 16), rng.uniform(-3, 3, 16)]
        )
        header = BatchHeader(
            region="r", replica="t", sequence=i, batch_size=16, camera=Camera(width=32, height=32),
            image_shape=(16, 32, 32, 3), samples=tuple(SampleInfo(scene_id="s", seed=k) for k in range(16)),
        )  # fmt: skip
        return Batch(header, rng.integers(0, 256, (16, 32, 32, 3), dtype=np.uint8), poses)

    seen: list[torch.Tensor] = []
    cfg = TrainConfig(
        model=ModelConfig(kind="hinted_residual", backbone="small", hidden=(32,)),
        steps=4, whitening_poses=1000, eval_every=0, log_every=1, checkpoint_every=4,
        self_hints=SelfHints(hint_self=0.5, hint_self_steps=2),
    )  # fmt: skip
    t = Trainer(cfg, LocalSource(make), tmp_path / "run")
    predict = t.model.predict

    def spy(emb: torch.Tensor, hint: torch.Tensor | None = None) -> torch.Tensor:
        if torch.is_grad_enabled() and hint is not None:  # the training pass, not a self pass
            seen.append(hint.detach().clone())
        return predict(emb, hint)

    t.model.predict = spy  # type: ignore[method-assign]
    t.train()
    hints = torch.cat(seen)
    assert len(seen) == 4 and float((hints.norm(dim=1) > 3).float().mean()) > 0  # far-off ones
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert state["config"]["self_hints"] == {"hint_self": 0.5, "hint_self_steps": 2}


def _on_a_hill(x: torch.Tensor, w: Whitening) -> torch.Tensor:
    metres = w.dewhiten64(x)[:, 0]
    return (metres - HILLS[0]).abs().lt(0.3) | (metres - HILLS[1]).abs().lt(0.3)


def refined_from_random_starts(
    model: PoseNet, w: Whitening, n: int, k: int, seed: int, max_iter: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(observations, (k, n, 5) answers): n views right over a landmark, each refined from
    k unit-normal first hints."""
    obs = torch.zeros(n, 1)
    gen = torch.Generator().manual_seed(seed)
    cfg = RefineConfig(tol=1e-4, max_iter=max_iter)
    finals = [
        refine(model, obs, first_hints(cfg, w, n, gen), cfg.tol, cfg.max_iter).final
        for _ in range(k)
    ]
    return obs, torch.stack(finals)


def test_every_rule_but_the_mean_finds_a_true_hill_on_the_trained_toy() -> None:
    """Views right over a landmark (offset 0): both hills are true places. This network
    learned them everywhere, so a single random start already ends on one; the mean of 16
    answers falls in the valley between, and the hypotheses are the two hills."""
    model, w = hills_model()
    obs, finals = refined_from_random_starts(model, w, n=200, k=16, seed=3, max_iter=50)
    assert float(_on_a_hill(finals[0], w).float().mean()) > 0.9
    picked = choose(model, obs, finals, "consensus")
    assert float(_on_a_hill(picked.chosen, w).float().mean()) > 0.9
    assert float(_on_a_hill(choose(model, obs, finals, "residual").chosen, w).float().mean()) > 0.9
    assert float(_on_a_hill(choose(model, obs, finals, "mean").chosen, w).float().mean()) < 0.1
    assert float((picked.n_hypotheses == 2).float().mean()) > 0.8
    tops = picked.top[0]
    assert len(tops) == 2 and tops[0][1] >= tops[1][1] and sum(t[1] for t in tops) == 1.0


def test_eight_first_hints_recall_both_hills_of_the_trained_toy() -> None:
    """Issue 26's mode recall on the toy whose truth is two-valued by construction: views
    right over a landmark have both hills as modes; refined from K = 8 unit-normal first
    hints, the answers reach both within 0.3 (a tenth of the hills' spacing) for more
    than 90 % of the modes, and the best of the eight is on a hill for every view."""
    from trainer.infer.modes import recall_and_best

    model, w = hills_model()
    _, finals = refined_from_random_starts(model, w, n=200, k=8, seed=5, max_iter=50)
    metres = w.dewhiten64(finals.reshape(-1, finals.shape[-1])).reshape(8, 200, -1)
    answers = metres[..., :2].numpy()
    modes = [[(HILLS[0], 0.0), (HILLS[1], 0.0)]] * 200
    truth = np.tile([HILLS[0], 0.0], (200, 1))
    scores = recall_and_best(answers, truth, modes, radius=0.3)
    assert float(scores["recall"].mean()) > 0.9
    assert float(scores["best_of_k_m"].max()) < 0.3
    # one hint an image recalls at most half of the two modes: the K hints are what recall
    one = recall_and_best(answers[:1], truth, modes, radius=0.3)
    assert float(one["recall"].max()) <= 0.5


BASIN = 2.0


class PassThroughHills(nn.Module):
    """The failure the short runs show, made exact: a network that refines towards a hill
    only within BASIN whitened units of it and passes every other hint through unchanged."""

    def __init__(self, w: Whitening) -> None:
        super().__init__()
        self.cfg = ModelConfig(kind="hinted_residual", backbone="small")
        self.whitening = w
        self.hills = torch.cat(
            [
                w.whiten(targets(torch.tensor([[x, 0.0, 100.0, 0.0]], dtype=torch.float64))).float()
                for x in HILLS
            ]
        )

    def predict(self, emb: torch.Tensor, hint: torch.Tensor | None = None) -> torch.Tensor:
        assert hint is not None
        d = torch.cdist(hint.float(), self.hills)  # (B, 2)
        near, which = d.min(dim=1)
        target = self.hills[which]
        pull = (near < BASIN).float()[:, None] * 0.5
        return hint + pull * (target - hint)


def test_consensus_beats_one_start_where_the_network_passes_hints_through() -> None:
    """From one unit-normal start, refinement ends on a hill only where the start fell in
    a hill's basin (about half the time here); the consensus of 16 starts is the hill
    where the refined answers pile up, for more than 90 % of the views."""
    _, w = hills_model()
    model = PassThroughHills(w)
    obs, finals = refined_from_random_starts(model, w, n=300, k=16, seed=4, max_iter=60)  # type: ignore[arg-type]
    single = float(_on_a_hill(finals[0], w).float().mean())
    consensus = float(_on_a_hill(choose(model, obs, finals, "consensus").chosen, w).float().mean())  # type: ignore[arg-type]

    assert 0.2 < single < 0.8, single
    assert consensus > 0.9, consensus
    # every passed-through hint is a fixed point too: the residual rule cannot tell them
    # from a hill, which is why consensus is the default choice
    residual = float(_on_a_hill(choose(model, obs, finals, "residual").chosen, w).float().mean())  # type: ignore[arg-type]
    assert residual < consensus


def test_hypotheses_group_answers_within_the_radius() -> None:
    a = torch.tensor([[0.0] * 5, [0.1] + [0.0] * 4, [3.0] + [0.0] * 4, [0.05] + [0.0] * 4])
    groups = hypotheses(a[:, None, :], radius=0.25)[0]
    assert [sorted(g.tolist()) for g in groups] == [[0, 1, 3], [2]]
    with pytest.raises(ValueError, match="unknown rule"):
        choose(hills_model()[0], torch.zeros(1, 1), a[:, None, :], "vote")  # type: ignore[arg-type]


def test_a_multi_hint_evaluation_answers_once_per_image_with_its_hypotheses(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from trainer.infer.evaluate import evaluate
    from trainer.infer.predictions import prediction_rows, read_predictions, write_predictions

    rng = np.random.default_rng(0)
    poses = np.column_stack(
        [rng.uniform(0, 4000, (12, 2)), rng.uniform(300, 400, 12), rng.uniform(-3, 3, 12)]
    )
    more = np.column_stack(
        [rng.uniform(0, 4000, (2000, 2)), rng.uniform(300, 400, 2000), rng.uniform(-3, 3, 2000)]
    )
    w = Whitening.fit(more, min_poses=1000)
    model = PoseNet(ModelConfig(kind="hinted_residual", backbone="small", hidden=(16,)), w).eval()
    images = torch.from_numpy(rng.integers(0, 256, (12, 32, 32, 3), dtype=np.uint8))
    cfg = RefineConfig(max_iter=5, hints=4, choose="consensus")
    r = evaluate(model, images, poses, cfg, name="hr", batch_size=5)
    assert r.name == "hr (4 hints, consensus)"
    assert r.predictions.shape == (12, 5) and r.truth.shape == (12, 4) and len(r.iterations) == 12
    assert r.n_hypotheses is not None and r.top is not None and len(r.top) == 12
    assert all(1 <= n <= 4 for n in r.n_hypotheses) and all(1 <= len(t) <= 3 for t in r.top)
    rows = prediction_rows(r, seed=0, start="normal", scenes=["s"])
    assert len(rows) == 12 and rows[0]["hypotheses"] == r.n_hypotheses[0]
    assert len(rows[0]["top"].split("; ")) == len(r.top[0])
    write_predictions(tmp_path / "p.csv", rows)
    back = read_predictions(tmp_path / "p.csv")
    assert back[0]["top"] == rows[0]["top"]
    # one row per hint without a rule, as before
    plain = evaluate(model, images, poses, RefineConfig(max_iter=5, hints=4), name="hr")
    assert plain.predictions.shape == (48, 5) and plain.n_hypotheses is None


class Doubling(nn.Module):
    """A Hinted Residual whose residual is its hint: each pass doubles what it is given."""

    def __init__(self, w: Whitening) -> None:
        super().__init__()
        self.cfg = ModelConfig(kind="hinted_residual", backbone="small", pose=w.kind)
        self.whitening = w

    def predict(self, emb: torch.Tensor, hint: torch.Tensor | None = None) -> torch.Tensor:
        assert hint is not None
        return 2 * hint


def test_a_6dof_answer_is_fed_back_as_a_pose_its_quaternion_of_unit_length() -> None:
    """The terrestrial loss ignores the predicted quaternion's length, so only the refinement
    can keep it on the unit sphere: every hint after the first is a unit quaternion on the
    training poses' side; an aerial model's answers are fed back as they are."""
    rng = np.random.default_rng(0)
    q = rng.normal([1, 0, 0, 0], 0.2, (2000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    poses = np.column_stack([rng.uniform(0, 10, (2000, 3)), q])
    w = Whitening.fit(poses, min_poses=1000)
    start = torch.randn(64, 7, generator=torch.Generator().manual_seed(1))
    r = refine(Doubling(w), torch.zeros(64, 8), start, max_iter=12)  # type: ignore[arg-type]
    quats = w.dewhiten(r.trajectory[1:].reshape(-1, 7).double())[:, 3:]
    assert torch.allclose(quats.norm(dim=1), torch.ones(len(quats), dtype=torch.float64), atol=1e-5)
    first = quats[torch.arange(len(quats)), (quats.abs() > 1e-9).int().argmax(dim=1)]
    assert bool((first > 0).all())
    _, aerial = hills_model()
    r = refine(Doubling(aerial), torch.zeros(4, 8), torch.ones(4, 5), max_iter=3)  # type: ignore[arg-type]
    assert torch.equal(r.trajectory[-1], torch.full((4, 5), 8.0))


def test_flipped_training_hints_turn_the_heading_a_half_turn_and_nothing_else() -> None:
    gen = torch.Generator().manual_seed(0)
    heading = torch.rand(4000, dtype=torch.float64) * 6.28
    truth = torch.column_stack(
        [torch.rand(4000, 3, dtype=torch.float64) * 1000, heading.cos(), heading.sin()]
    )
    out = hint_targets(HintNoise(hint_flip=0.3), truth, gen)
    flipped = (out[:, 3:] + truth[:, 3:]).abs().sum(dim=1) < 1e-12
    kept = (out - truth).abs().sum(dim=1) == 0
    assert bool((flipped | kept).all()) and 0.27 < float(flipped.double().mean()) < 0.33
    assert torch.equal(out[:, :3], truth[:, :3])
    # the paper's hints: the truth itself, and no draw from the hint generator
    before = gen.get_state()
    assert hint_targets(HintNoise(), truth, gen) is truth
    assert torch.equal(gen.get_state(), before)


def test_flipped_hints_are_refused_for_poses_without_a_heading() -> None:
    from pydantic import ValidationError

    from trainer.train import TrainConfig

    with pytest.raises(ValidationError, match=r"hint_flip 0\.5: it turns an aerial heading"):
        TrainConfig(model=ModelConfig(pose="6dof"), hint_noise=HintNoise(hint_flip=0.5))
    with pytest.raises(ValueError, match="6-DoF poses have none"):
        hint_targets(HintNoise(hint_flip=0.5), torch.zeros(3, 7), torch.Generator())


def test_the_prior_rule_picks_the_hypothesis_the_fix_makes_likely() -> None:
    """Views over a landmark both hills explain: the consensus takes the better supported
    hill; a fix near the other hill makes the prior rule take that one, and orders the
    hypotheses by its weight."""
    from trainer.infer.hints import Prior

    model, w = hills_model()
    obs, finals = refined_from_random_starts(model, w, n=40, k=16, seed=3, max_iter=50)
    consensus = choose(model, obs, finals, "consensus")
    ok = [i for i, t in enumerate(consensus.top) if len(t) == 2]
    assert len(ok) > 20
    to_xy = lambda m: w.dewhiten64(m)[:, :2]  # noqa: E731
    # a fix at the less supported hill of each view, with a sigma a tenth of their spacing
    other = torch.stack([consensus.top[i][1][0] if i in ok else consensus.top[i][0][0]
                         for i in range(len(consensus.top))])  # fmt: skip
    spacing = float(torch.linalg.norm(to_xy(torch.stack([consensus.top[ok[0]][0][0]]))
                                      - to_xy(torch.stack([consensus.top[ok[0]][1][0]]))))  # fmt: skip
    prior = Prior(to_xy(other), 0.1 * spacing, to_xy)
    picked = choose(model, obs, finals, "prior", prior=prior)
    for i in ok:
        assert torch.allclose(picked.chosen[i], other[i], atol=1e-5)
        assert torch.allclose(picked.top[i][0][0], other[i], atol=1e-5)  # its pick first
    with pytest.raises(ValueError, match="needs a position fix"):
        choose(model, obs, finals, "prior")
    with pytest.raises(ValueError, match="--start informed"):
        RefineConfig(hints=16, choose="prior")
