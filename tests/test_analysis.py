"""The convergence analysis (docs/theory.md) against closed forms, the general bound, and the real
update code (TabularQUpdate on a QTable) iterated on a self-loop."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch
from helpers import load_script

from dcm_torchrl import analysis as an
from dcm_torchrl.compose import compose_config
from dcm_torchrl.config import DCMConfig, HystereticConfig, IQLConfig, VDNConfig

ROOT = Path(__file__).resolve().parents[1]
N_VALUES = (1, 2, 3, 8)
D = torch.float64


def close(a, b, atol):
    """``allclose`` with an absolute tolerance only (its default rtol=1e-5 hides float32 rounding)."""
    return torch.allclose(a, torch.as_tensor(b, dtype=a.dtype), rtol=0.0, atol=atol)


def uniform64(n):
    return torch.full((n, n), 1.0 / n, dtype=D)  # the package's uniform64(n) is float32


def generator(seed=0):
    return torch.Generator().manual_seed(seed)


def random_matrices(n, gen, count=40):
    """Dense, sparse and permutation row-stochastic matrices ``[C, n, n]``."""
    return torch.cat(
        [
            an.random_row_stochastic(count, n, gen),
            an.random_row_stochastic(count, n, gen, sparsity=0.7),
            an.random_permutations(count // 4, n, gen),
        ]
    )


# ---------------------------------------------------------------------------- the paper's case
@pytest.mark.parametrize("n", N_VALUES)
@pytest.mark.parametrize("alpha,gamma", [(0.9, 0.9), (0.3, 0.5), (1.0, 0.0)])
def test_uniform_closed_form_eq_13_14(n, alpha, gamma):
    system = an.update_matrix(uniform64(n), alpha, gamma)
    # eq. (12): diagonal alpha (gamma / n - 1), off-diagonal alpha gamma / n
    expected = torch.full((n, n), alpha * gamma / n, dtype=D) - alpha * torch.eye(n, dtype=D)
    assert close(system.A, expected, atol=1e-15)
    spec = an.spectrum(system.A)
    assert (spec.eig_A.imag == 0).all()
    closed = an.uniform_closed_form(n, alpha, gamma)  # -alpha (n - 1 times), -alpha (1 - gamma)
    assert close(spec.eig_A.real, closed, atol=1e-12)
    assert (closed == -alpha).sum() >= n - 1
    assert spec.max_real.item() == pytest.approx(-alpha * (1 - gamma), abs=1e-12)
    rho = max(abs(1 - alpha), 1 - alpha * (1 - gamma)) if n > 1 else 1 - alpha * (1 - gamma)
    assert spec.radius.item() == pytest.approx(rho, abs=1e-12)


def test_uniform_fixed_point_in_closed_form():
    # (I - gamma J/n)^{-1} = I + gamma / (1 - gamma) J/n: Q*_i = R_i + gamma / (1 - gamma) mean(R)
    n, gamma = 5, 0.9
    reward = torch.randn(n, generator=generator(), dtype=D)
    q_star = an.fixed_point(an.update_matrix(uniform64(n), 0.7, gamma), reward)
    assert close(q_star, reward + gamma / (1 - gamma) * reward.mean(), atol=1e-12)
    q_iql = an.fixed_point(an.update_matrix(torch.eye(n), 0.7, gamma), reward)
    assert close(q_iql, reward / (1 - gamma), atol=1e-12)


# ---------------------------------------------------------------------------- any row-stochastic f
@pytest.mark.parametrize("n", (1, 2, 3, 5, 8))
def test_general_bound_on_random_row_stochastic_matrices(n):
    f = random_matrices(n, generator(n))  # [C, n, n]
    if n >= 3:  # permutation cycles: complex eigenvalues of f on the unit circle
        assert (torch.linalg.eigvals(f).imag.abs() > 1e-6).any()
    eye = torch.eye(n, dtype=D)
    for alpha, gamma in [(0.9, 0.9), (0.1, 0.99), (1.0, 0.5), (0.5, 0.0), (0.05, 0.3)]:
        bound = an.general_bound(alpha, gamma)
        A = an.update_matrix_batch(f, alpha, gamma)  # [C, n, n]
        spec = an.spectrum(A)
        # Re eig(A) <= alpha (gamma - 1) and rho(I + A) <= 1 - alpha (1 - gamma), both attained on 1
        assert close(spec.max_real, torch.tensor(bound.max_real, dtype=D), atol=1e-9)
        assert close(spec.radius, torch.tensor(bound.radius, dtype=D), atol=1e-9)
        assert bound.radius == pytest.approx(1 - alpha * (1 - gamma))
        # every eigenvalue of I + A in the disc |z - (1 - alpha)| <= alpha gamma
        assert ((spec.eig_M - (1 - alpha)).abs() <= alpha * gamma + 1e-9).all()
        # and I + A is a sup-norm contraction with the same factor (no transient growth)
        norm = (eye + A).abs().sum(-1).max(-1).values  # [C]
        assert close(norm, torch.tensor(bound.radius, dtype=D), atol=1e-12)


def test_continuous_criterion_is_not_enough_for_the_discrete_update():
    # f = swap has eigenvalue -1: eig(I + A) = 1 - alpha - alpha gamma < -1 for alpha > 2/(1+gamma)
    swap = torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=D)
    alpha, gamma = 1.2, 0.9
    assert alpha > an.general_bound(alpha, gamma).alpha_stable
    spec = an.spectrum(an.update_matrix(swap, alpha, gamma).A)
    assert spec.max_real < 0 and spec.radius > 1  # Re < 0 everywhere, yet the update diverges
    limit = an.step_limit(an.update_matrix(swap, alpha, gamma).A, alpha)
    assert limit == pytest.approx(2 / (1 + gamma))
    assert an.step_limit(an.update_matrix(uniform64(4), 0.9, 0.9).A, 0.9) == pytest.approx(2.0)


# ---------------------------------------------------------------------------- VDN
@pytest.mark.parametrize("n", N_VALUES)
@pytest.mark.parametrize("step", ["joint", "per_robot"])
def test_vdn_spectrum(n, step):
    alpha, gamma = 0.9, 0.9
    s = alpha / n if step == "joint" else alpha
    spec = an.spectrum(an.vdn_update(n, alpha, gamma, step).A)
    expected = torch.tensor([-s * n * (1 - gamma)] + [0.0] * (n - 1), dtype=D).sort().values
    assert close(spec.eig_A.real, expected, atol=1e-12)
    assert spec.marginal.item() == n - 1  # only the sum is determined
    assert spec.radius_off_marginal.item() == pytest.approx(abs(1 - s * n * (1 - gamma)))


def test_vdn_instability_boundary():
    alpha, gamma = 0.9, 0.9
    assert an.vdn_critical_robots(alpha, gamma, "joint") is None
    assert an.vdn_critical_robots(alpha, gamma, "per_robot") == 23  # 2 / (0.9 * 0.1) = 22.2
    assert an.vdn_critical_robots(alpha, 0.0, "per_robot") == 3  # terminal: alpha n >= 2
    assert an.vdn_critical_robots(1.0, 0.5, "per_robot") == 4  # exactly on the boundary counts
    for n in (22, 23):
        off = an.spectrum(an.vdn_update(n, alpha, gamma, "per_robot").A).radius_off_marginal
        assert (off < 1) == (n < 23)
    assert an.step_limit(an.vdn_update(8, alpha, gamma, "per_robot").A, alpha) == pytest.approx(2.5)
    assert an.step_limit(an.vdn_update(8, alpha, gamma, "joint").A, alpha) == pytest.approx(20.0)


@pytest.mark.parametrize(
    "n,gamma,terminal,factor",
    [(2, 0.9, True, -0.8), (3, 0.9, True, -1.7), (22, 0.9, False, -0.98), (23, 0.9, False, -1.07)],
)
def test_vdn_per_robot_real_update_at_the_boundary(n, gamma, terminal, factor):
    cfg = VDNConfig(alpha=0.9, gamma=gamma, step="per_robot")
    check = an.empirical_check(cfg, n, steps=30, terminal=terminal)
    assert check["measured"] == pytest.approx(abs(factor), rel=1e-6)
    assert (check["errors"][-1] < check["errors"][0]) == (abs(factor) < 1)
    assert check["orthogonal_drift"] < 1e-9 * check["history"].abs().max()


@pytest.mark.parametrize("step", ["joint", "per_robot"])
def test_vdn_real_update_sum_converges_orthogonal_part_stays(step):
    n, alpha, gamma = 4, 0.9, 0.9
    gen = generator(1)
    reward = torch.randn(n, generator=gen, dtype=D)
    q0 = 3 * torch.randn(n, generator=gen, dtype=D)
    cfg = VDNConfig(alpha=alpha, gamma=gamma, step=step)
    check = an.empirical_check(cfg, n, reward=reward, q0=q0, steps=400)
    history = check["history"]  # [K + 1, n]
    system = an.vdn_update(n, alpha, gamma, step)
    one_step = history[:-1] @ system.M.T + system.B @ reward  # the linear model, step by step
    assert close(history[1:], one_step, atol=1e-12)
    assert history[-1].sum().item() == pytest.approx(reward.sum().item() / (1 - gamma), abs=1e-9)
    centred = history - history.mean(-1, keepdim=True)  # the part orthogonal to 1
    assert close(centred, q0 - q0.mean(), atol=1e-12)
    assert close(history[-1], an.fixed_point(system, reward, q0), atol=1e-9)
    s = alpha / n if step == "joint" else alpha
    assert check["measured"] == pytest.approx(abs(1 - s * n * (1 - gamma)), rel=1e-4)


# ---------------------------------------------------------------------------- DCM / IQL, real code
def _cases():
    gen = generator(2)
    n = 5
    cells = torch.tensor([[0, 0], [0, 1], [1, 1], [5, 5], [5, 7]])  # two neighbour clusters
    return [
        ("uniform", DCMConfig(correlation="uniform"), None, None),
        ("identity", DCMConfig(correlation="identity"), None, None),
        ("iql", IQLConfig(), None, None),
        ("self", DCMConfig(correlation="self", self_weight=0.3), None, None),
        ("random dense", DCMConfig(), an.random_row_stochastic(1, n, gen)[0], None),
        ("random sparse", DCMConfig(), an.random_row_stochastic(1, n, gen, 0.7)[0], None),
        ("permutation", DCMConfig(), an.random_permutations(1, n, gen)[0], None),
        ("neighbors", DCMConfig(correlation="neighbors", radius=2.0), None, cells),
    ]


@pytest.mark.parametrize("label,cfg,matrix,position", _cases(), ids=[c[0] for c in _cases()])
def test_real_update_follows_the_linear_model(label, cfg, matrix, position):
    n, alpha, gamma = 5, 0.7, 0.8
    cfg.alpha, cfg.gamma = alpha, gamma
    reward = torch.randn(n, generator=generator(3), dtype=D)
    learner = an.self_loop_learner(cfg, n, matrix=matrix)
    t = an.self_loop_transition(reward, position=position)
    f = an.used_correlation(learner, t)  # what the loss really uses (float32 for a static f)
    if label == "neighbors":  # two clusters: f is block-uniform
        assert close(f[:3, :3], torch.full((3, 3), 1 / 3, dtype=D), atol=1e-7)
        assert f[:3, 3:].abs().sum() == 0
    system = an.update_matrix(f, alpha, gamma)
    history = an.iterate_update(learner, t, 120)  # [121, n], from Q = 0

    # 1. step by step, the code *is* the affine map Q -> (I + A) Q + alpha R
    assert close(history[1:], history[:-1] @ system.M.T + system.B @ reward, atol=1e-12)
    # 2. it goes to Q* = -A^{-1} alpha R = (I - gamma f)^{-1} R, contracting the sup-norm error
    q_star = an.fixed_point(system, reward)
    eye = torch.eye(n, dtype=D)
    assert close(q_star, torch.linalg.solve(eye - gamma * f, reward), atol=1e-12)
    errors = (history - q_star).abs().max(-1).values  # [121]
    bound = an.general_bound(alpha, gamma).radius
    norm = system.M.abs().sum(-1).max()  # ||I + A||_inf: the bound, up to f's float32 rounding
    assert norm.item() == pytest.approx(bound, abs=1e-7)
    assert (errors[1:] <= norm * errors[:-1] + 1e-12).all()
    assert errors[-1] < 1e-6 * errors[0]
    # 3. each eigen-mode decays at its own eigenvalue of I + A
    eig, coords = an.modal_coordinates(history[:30] - q_star, system.M)  # [n], [30, n]
    assert close(coords[1:], coords[:-1] * eig, atol=1e-9)
    # 4. the error ratio tends to the spectral radius, 1 - alpha (1 - gamma) for every f
    rho = an.spectrum(system.A).radius.item()
    assert rho == pytest.approx(bound, abs=1e-6)
    assert an.measured_rate(errors) == pytest.approx(rho, rel=1e-3)


def test_lockstep_environments_do_not_change_the_trajectory():
    n, reward = 3, torch.tensor([1.0, -2.0, 0.5], dtype=D)
    runs = []
    for num_envs in (1, 4):
        learner = an.self_loop_learner(DCMConfig(), n)
        t = an.self_loop_transition(reward, num_envs=num_envs)
        runs.append(an.iterate_update(learner, t, 20))
    assert close(runs[0], runs[1], atol=1e-14)


# ---------------------------------------------------------------------------- hysteresis
def test_hysteretic_pieces_with_the_real_update():
    alpha, beta, gamma = 0.9, 0.1, 0.9
    reward = torch.tensor([1.0, -1.0, 0.5], dtype=D)
    q_star = reward / (1 - gamma)
    q0 = q_star + torch.tensor([5.0, -5.0, -5.0], dtype=D)  # robot 0 above (TD < 0), others below
    cfg = HystereticConfig(alpha=alpha, beta=beta, gamma=gamma)
    check = an.empirical_check(cfg, 3, reward=reward, q0=q0, steps=40)
    e = check["history"] - q_star  # [41, 3]; with f = I every robot is its own scalar system
    ratio = e[1:] / e[:-1]
    assert close(ratio[:, 0], 1 - beta * (1 - gamma), atol=1e-8)
    assert close(ratio[:, 1:], 1 - alpha * (1 - gamma), atol=1e-8)
    pieces = an.linearise(cfg, 3, torch.eye(3, dtype=D))
    assert [p[0] for p in pieces] == ["TD >= 0", "TD < 0"]
    radii = [an.spectrum(p[3].A).radius.item() for p in pieces]
    assert radii == pytest.approx([1 - alpha * (1 - gamma), 1 - beta * (1 - gamma)])


def test_dcm_with_hysteresis_switches_pieces_but_contracts():
    n, alpha, beta, gamma = 4, 0.9, 0.2, 0.8
    gen = generator(4)
    reward = torch.randn(n, generator=gen, dtype=D)
    q0 = 10 * torch.randn(n, generator=gen, dtype=D)
    cfg = DCMConfig(alpha=alpha, gamma=gamma, beta=beta)
    check = an.empirical_check(cfg, n, reward=reward, q0=q0, steps=600)
    q = check["history"]  # [601, n]
    f = torch.full((n, n), 1 / n, dtype=D)
    delta = reward + gamma * q[:-1] @ f.T - q[:-1]  # [600, n] the TD errors the code saw
    rate = torch.where(delta < 0, torch.tensor(beta, dtype=D), torch.tensor(alpha, dtype=D))
    assert close(q[1:], q[:-1] + rate * delta, atol=1e-12)
    assert (delta < 0).any() and (delta > 0).any()  # both pieces were used
    # every piece is a sup-norm contraction around the same Q*: the switched system converges
    q_star = an.fixed_point(an.update_matrix(f, alpha, gamma), reward)
    errors = (q - q_star).abs().max(-1).values
    assert (errors[1:] <= (1 - beta * (1 - gamma)) * errors[:-1] + 1e-9).all()
    assert errors[-1] < 1e-9 * errors[0]


# ---------------------------------------------------------------------------- reports, bad input
def test_analyze_reports_closed_form_bound_and_layouts():
    report = an.analyze(DCMConfig(), 8, empirical_steps=300)
    assert report["closed_form"]["alpha"]["max_abs_difference"] < 1e-12
    assert report["cases"][0]["eig_A_text"] == "-0.9 (x7), -0.09"
    assert report["cases"][0]["radius"] == pytest.approx(0.91)
    assert report["empirical"]["measured_rate"] == pytest.approx(0.91, rel=1e-4)
    dyn = an.analyze(DCMConfig(correlation="neighbors"), 6, samples=200, empirical_steps=0)
    lay = dyn["layouts"]
    assert lay["samples"] == 200 and lay["radius"]["max"] == pytest.approx(0.91)
    assert sum(lay["slowest_multiplicity"].values()) == 200
    # the worst layout has the most modes at the slowest rate
    assert int(max(lay["slowest_multiplicity"], key=int)) == sum(
        abs(z[0] - (0.91 - 1)) < 1e-9 for z in dyn["cases"][0]["eig_A"]
    )
    json.dumps(an.json_ready(dyn))  # JSON-ready


@pytest.mark.parametrize(
    "call,match",
    [
        (
            lambda: an.as_correlation([[0.5, 0.6], [0.0, 1.0]]),
            r"matrix=\[\[0.5, 0.6\], \[0.0, 1.0\]\]",
        ),
        (lambda: an.as_correlation([[1.5, -0.5], [0.0, 1.0]]), "non-negative"),
        (lambda: an.as_correlation([[1.0], [0.5, 0.5]]), "not a square matrix"),
        (lambda: an.as_correlation(torch.eye(3), n=2), r"2 robots need an \[2, 2\] matrix"),
        # the scalars the analysis linearises come from validated configs: the rule lives there
        (lambda: an.analyze(DCMConfig(alpha=0.0), 2), "algo.alpha=0.0 is not allowed"),
        (lambda: an.analyze(DCMConfig(gamma=1.0), 2), "algo.gamma=1.0 is not allowed"),
        (lambda: an.analyze(VDNConfig(step="both"), 2), "algo.step='both' is not allowed"),
        (lambda: an.analyze(VDNConfig(), 2, matrix=[[1, 0], [0, 1]]), "only used by algo=dcm"),
    ],
)
def test_bad_input_names_the_value(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_importing_the_analysis_does_not_import_matplotlib(monkeypatch):
    # matplotlib serves scripts/analyze.py's figures only: plots imports it when it draws. The
    # package's modules are imported afresh with matplotlib blocked, then the originals restored.
    import dcm_torchrl

    importlib.import_module("dcm_torchrl.analysis.plots")  # so that its original comes back too
    for name in [m for m in sys.modules if m.split(".")[:2] == ["dcm_torchrl", "analysis"]]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # importing it now raises ImportError
    monkeypatch.setattr(dcm_torchrl, "analysis", an)
    fresh = importlib.import_module("dcm_torchrl.analysis")
    importlib.import_module("dcm_torchrl.analysis.plots")
    assert fresh is not an and fresh.spectrum is not an.spectrum  # really imported again


# ---------------------------------------------------------------------------- the script
def _script():
    return load_script("analyze")


def _compose(*overrides):
    return compose_config(overrides, config_name="analyze", validate=False).cfg


def test_script_runs_and_writes_its_files(tmp_path, monkeypatch, capsys):
    """``python scripts/analyze.py ...`` through its Hydra ``main``, in this process."""
    from hydra.core.global_hydra import GlobalHydra

    out = tmp_path / "report"
    argv = ["analyze.py", "robots=3", "algo=dcm", "algo.alpha=0.9", "algo.gamma=0.9"]
    monkeypatch.setattr(sys, "argv", [*argv, "empirical_steps=100", f"out={out}"])
    try:
        _script().main()
    finally:
        GlobalHydra.instance().clear()
    printed = capsys.readouterr().out
    assert "| self-loop | - | -0.9 (x2), -0.09 |" in printed
    report = json.loads((out / "report.json").read_text())
    assert report["robots"] == 3 and report["cases"][0]["radius"] == pytest.approx(0.91)
    assert (out / "spectrum.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "report.md").read_text().startswith("### dcm[uniform]")
    assert (out / "report.md").read_text().strip() in printed


def test_script_sweep_and_bad_matrix(tmp_path, capsys):
    script = _script()
    out = script.run(
        _compose("robots=3", "sweep=true", "samples=50", "empirical_steps=50", f"out={tmp_path}")
    )
    for name in ("sweep.md", "sweep.json", "spectra.png", "vdn_step.png", "neighbors.png"):
        assert (out / name).stat().st_size > 0, name
    result = json.loads((out / "sweep.json").read_text())
    assert [r["algo"] for r in result["reports"]] == [
        "dcm[uniform]",
        "dcm[self w=0.5]",
        "dcm[neighbors r=2]",
        "iql",
        "hysteretic[beta=0.1]",
        "vdn[joint]",
        "vdn[per_robot]",
    ]
    assert result["random"]["holds"]
    assert "the bound holds" in capsys.readouterr().out
    with pytest.raises(
        ValueError, match=r"matrix=\[\[0.5, 0.6\], \[0.0, 1.0\]\] is not a correlation"
    ):
        script.run(_compose("robots=2", "matrix=[[0.5,0.6],[0,1]]", f"out={tmp_path}"))
    with pytest.raises(ValueError, match="algo.alpha=1.5 is not allowed"):
        script.run(_compose("algo.alpha=1.5", f"out={tmp_path}"))
    with pytest.raises(ValueError, match="algo=reference"):
        script.run(_compose("algo=reference", f"out={tmp_path}"))
    assert not math.isnan(result["reports"][0]["cases"][0]["radius"])


@pytest.mark.parametrize("algo", ["iql", "vdn"])
def test_script_sweep_from_any_algorithm(tmp_path, algo):
    """The sweep takes alpha and gamma from the chosen algorithm, and the options it lacks
    (self_weight, radius, beta) from the config dataclasses' defaults."""
    out = _script().run(
        _compose(
            f"algo={algo}",
            "algo.alpha=0.5",
            "robots=2",
            "sweep=true",
            "samples=20",
            "empirical_steps=10",
            f"out={tmp_path}",
        )
    )
    result = json.loads((out / "sweep.json").read_text())
    assert result["alpha"] == 0.5
    assert "hysteretic[beta=0.1]" in [r["algo"] for r in result["reports"]]
    assert "dcm[self w=0.5]" in [r["algo"] for r in result["reports"]]
