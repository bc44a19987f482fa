"""Neural value functions: the fast sine, the fused network pass against autodiff, the value
function's derivatives and levels, the loss, resumable training, files and verification."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _systems import SimpleMotion

from hjgym import _files as rio
from hjgym._files import ValueFunctionFileError
from hjgym._math import sincos
from hjgym.problems.neural import dubins_disk, rocket
from hjgym.reach.neural import NeuralProblem, SineNetwork, TrainConfig, initial_value_function, train
from hjgym.reach.neural import io as nio
from hjgym.reach.neural import training as tr
from hjgym.reach.neural.loss import hji_residual, loss_and_grad
from hjgym.reach.neural.verification import max_violations, verify
from hjgym.sets import Sphere

TINY = TrainConfig(width=16, depth=2, batch_size=256, steps=6, pretrain_steps=2, curriculum_steps=3,
                   learning_rate=1e-3, checkpoint_every=2, log_every=2)


def test_sincos_matches_numpy():
    x = np.concatenate([np.linspace(-500, 500, 200_001), np.linspace(-4, 4, 10_001)]).astype(np.float32)
    s, c = (np.asarray(a) for a in sincos(jnp.asarray(x)))
    np.testing.assert_allclose(s, np.sin(x.astype(np.float64)), atol=3e-7)
    np.testing.assert_allclose(c, np.cos(x.astype(np.float64)), atol=3e-7)


@pytest.mark.slow
def test_fused_pass_matches_autodiff():
    net = SineNetwork.init(jax.random.PRNGKey(0), 5, 24, 3)
    z = jax.random.uniform(jax.random.PRNGKey(1), (64, 5), minval=-1, maxval=1)
    o, g = net.value_and_input_grad(z)
    np.testing.assert_allclose(o, net.forward(z), atol=1e-6)
    np.testing.assert_allclose(g, jax.vmap(jax.grad(net.forward))(z), atol=1e-5)

    def loss(n, fused):
        o, g = n.value_and_input_grad(z, fused)
        return jnp.sum(jnp.sin(o)) + jnp.sum(jnp.abs(g[:, 1:] * o[:, None])) + jnp.sum(g[:, 0] ** 2)

    grad = jax.jit(jax.grad(loss), static_argnums=1)
    fused, reference = grad(net, True), grad(net, False)
    for a, b in zip(jax.tree.leaves(fused), jax.tree.leaves(reference), strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5 * float(jnp.max(jnp.abs(b))))


@pytest.mark.slow
def test_bfloat16_backward_is_close_to_float32():
    """The bfloat16 backward's gradient against autodiff in float32: the width x width products'
    operands rounded to 8 bits, so about 0.3% per leaf, the direction nearly exact; the input
    layer's products and the values themselves stay float32 (exact to float32 rounding)."""
    net = SineNetwork.init(jax.random.PRNGKey(0), 8, 64, 3)
    z = jax.random.uniform(jax.random.PRNGKey(1), (512, 8), minval=-1, maxval=1)

    def loss(n, fused, precision):
        o, g = n.value_and_input_grad(z, fused, precision)
        return jnp.sum(jnp.abs(g[:, 0] + 0.3 * g[:, 1:].sum(axis=1) - o))

    grad = jax.jit(jax.grad(loss), static_argnums=(1, 2))
    reference, low = grad(net, False, "float32"), grad(net, True, "bfloat16")
    ref_leaves, low_leaves = jax.tree.leaves(reference), jax.tree.leaves(low)
    flat = [np.concatenate([np.ravel(a) for a in leaves]) for leaves in (ref_leaves, low_leaves)]
    cosine = float(flat[0] @ flat[1] / np.linalg.norm(flat[0]) / np.linalg.norm(flat[1]))
    assert cosine > 0.9999
    for a, b in zip(low_leaves, ref_leaves, strict=True):
        assert float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b)) < 0.01  # measured 0.1-0.4%
    # the input layer's product is float32, but its cotangent comes through the bfloat16 layers
    assert not np.array_equal(np.asarray(low_leaves[0]), np.asarray(ref_leaves[0]))
    o32, g32 = net.value_and_input_grad(z)
    o16, g16 = net.value_and_input_grad(z, True, "bfloat16")
    np.testing.assert_array_equal(o16, o32)
    np.testing.assert_array_equal(g16, g32)


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_siren_initialisation_bounds():
    net = SineNetwork.init(jax.random.PRNGKey(3), 7, 64, 3, w0=30.0)
    assert float(jnp.max(jnp.abs(net.weights[0]))) <= 1 / 7
    for w in net.weights[1:]:
        assert float(jnp.max(jnp.abs(w))) <= math.sqrt(6 / 64) / 30 + 1e-9
    assert [w.shape for w in net.weights] == [(64, 7), (64, 64), (64, 64), (1, 64)]


@pytest.fixture(scope="module")
def neural_dubins_vf():
    problem = dubins_disk()
    vf = initial_value_function(problem, TINY)
    # a network that is not almost zero, so the derivative checks mean something
    net = jax.tree.map(lambda a: a * 3.0, vf.network)
    return problem, vf.with_network(net)


@pytest.mark.slow  # 19 s on 2 cores: past the fast loop's budget of 3 s a test
def test_exact_form_meets_the_boundary_condition(neural_dubins_vf):
    problem, vf = neural_dubins_vf
    x = np.random.default_rng(0).uniform(problem.lo, problem.hi, (50, 3)).astype(np.float32)
    np.testing.assert_allclose(vf.value(x, problem.horizon), jax.vmap(problem.target)(x), atol=1e-6)
    assert not np.allclose(vf.value(x, 0.0), jax.vmap(problem.target)(x), atol=1e-3)


@pytest.mark.slow  # 10 s on 2 cores: past the fast loop's budget of 3 s a test
def test_derivatives_match_finite_differences(neural_dubins_vf):
    problem, vf = neural_dubins_vf
    x = jnp.asarray([[0.3, -0.4, 0.7], [-0.6, 0.5, -2.0]], jnp.float32)
    t = jnp.asarray([0.2, 0.6], jnp.float32)
    grad, dt = vf.gradient(x, t), vf.time_derivative(x, t)
    h = 1e-3
    for i in range(3):
        e = jnp.zeros(3).at[i].set(h)
        fd = (vf.value(x + e, t) - vf.value(x - e, t)) / (2 * h)
        np.testing.assert_allclose(grad[:, i], fd, rtol=2e-2, atol=2e-3)
    np.testing.assert_allclose(dt, (vf.value(x, t + h) - vf.value(x, t - h)) / (2 * h), rtol=2e-2, atol=2e-3)
    v, dt2, grad2 = vf.value_and_derivatives(x, t)
    # two float32 programs for the same derivatives (summation orders differ between them and
    # between CPUs: 3e-6 apart on an AMD EPYC): 256 ulps of the derivatives' own scale
    scale = float(np.finfo(np.float32).eps) * 256 * (1.0 + float(jnp.max(jnp.abs(grad))) + float(jnp.max(jnp.abs(dt))))
    np.testing.assert_allclose(grad2, grad, rtol=0, atol=scale)
    np.testing.assert_allclose(dt2, dt, rtol=0, atol=scale)
    assert vf.value(x[0], 0.2).shape == () and vf.gradient(x[0]).shape == (3,)
    assert vf.value(np.zeros((4, 5, 3)), 0.1).shape == (4, 5)


def test_periodic_in_angles_and_levels(neural_dubins_vf):
    _, vf = neural_dubins_vf
    x = jnp.asarray([[0.2, 0.1, 1.0]])
    np.testing.assert_allclose(vf.value(x), vf.value(x + jnp.asarray([0, 0, 2 * math.pi])), atol=1e-5)
    shifted = vf.with_level(0.25)
    np.testing.assert_allclose(shifted.value(x), vf.value(x) - 0.25, atol=1e-6)
    np.testing.assert_allclose(shifted.gradient(x), vf.gradient(x), atol=1e-6)
    assert bool(vf.in_domain(jnp.asarray([0.0, 0.0, 7.0]))) and not bool(vf.in_domain(jnp.asarray([1.5, 0, 0])))


@pytest.mark.slow  # 6 s on 2 cores: past the fast loop's budget of 3 s a test
def test_residual_is_the_variational_inequality(neural_dubins_vf):
    problem, vf = neural_dubins_vf
    x = jnp.asarray(np.random.default_rng(1).uniform(problem.lo, problem.hi, (32, 3)), jnp.float32)
    t = jnp.linspace(0.0, problem.horizon, 32)
    r, _ = jax.jit(lambda vf: hji_residual(vf, problem.dynamics, x, t))(vf)
    v, dv_dt, grad = vf.value_and_derivatives(x, t)
    ham = jax.jit(jax.vmap(lambda a, p: problem.dynamics.hamiltonian(a, p, "safety")))(x, grad)
    np.testing.assert_allclose(r, jnp.minimum(dv_dt + ham, jax.vmap(problem.target)(x) - v), atol=1e-5)


@pytest.mark.slow
def test_chunked_loss_equals_one_pass(neural_dubins_vf):
    problem, vf = neural_dubins_vf
    cfg = TINY.replace(batch_size=512)
    x, t, bd = tr.sample_batch(jax.random.PRNGKey(4), 5, problem, cfg)
    run = jax.jit(lambda vf, chunk, streams: loss_and_grad(vf, problem.dynamics, x, t, bd, chunk=chunk,
                                                           n_boundary=cfg.n_boundary(), streams=streams),
                  static_argnums=(1, 2))
    l1, g1 = run(vf, 512, 1)
    for chunk, streams in [(128, 1), (128, 2), (64, 4)]:  # 4, 2 x 2 and 2 x 4 chunks
        l2, g2 = run(vf, chunk, streams)
        np.testing.assert_allclose(l1, l2, rtol=1e-5)
        for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5 * float(jnp.max(jnp.abs(b))))
    with pytest.raises(ValueError, match="streams 3 does not divide"):
        run(vf, 128, 3)


def test_curriculum_widens_from_the_horizon():
    cfg = TINY.replace(pretrain_steps=10, curriculum_steps=100)
    problem = dubins_disk()
    _, t0, bd = tr.sample_batch(jax.random.PRNGKey(0), 3, problem, cfg)
    assert np.all(np.asarray(t0) == problem.horizon)  # pretraining: t = T only
    _, t, bd = tr.sample_batch(jax.random.PRNGKey(0), 59, problem, cfg)  # half-way through the curriculum
    t = np.asarray(t)
    assert t.min() >= problem.horizon * 0.5 - 1e-6 and t.min() < problem.horizon * 0.52
    assert np.all(t[np.asarray(bd)] == problem.horizon) and np.asarray(bd).sum() == cfg.n_boundary()


def test_fingerprint_ignores_speed_settings_only():
    p = dubins_disk()
    f = tr.fingerprint(p, TINY)
    assert tr.fingerprint(p, TINY.replace(steps=99, chunk_size=64, streams=4, devices=1, checkpoint_every=7)) == f
    assert TINY.replace(batch_size=1024, chunk_size=256, streams=3).resolved_streams() == 2  # a divisor of 4
    with pytest.raises(ValueError, match=r"devices = 3, but jax has 1 local cpu device"):
        TINY.replace(devices=3).resolved_devices()
    with pytest.raises(ValueError, match="devices must be >= 1"):
        TINY.replace(devices=0)
    assert tr.fingerprint(p, TINY.replace(backward_precision="bfloat16")) != f
    assert tr.fingerprint(p, TINY.replace(seed=1)) != f
    assert tr.fingerprint(p, TINY.replace(width=32)) != f
    assert tr.fingerprint(dubins_disk(radius=0.3), TINY) != f
    assert tr.fingerprint(p, TINY.replace(lr_half_life=None)) == f  # a later field, at its default: left out
    assert tr.fingerprint(p, TINY.replace(lr_half_life=100)) != f
    with pytest.raises(ValueError, match="form"):
        TrainConfig(form="nope")
    with pytest.raises(ValueError, match="lr_half_life must be >= 1 or None; got 0"):
        TrainConfig(lr_half_life=0)


def test_learning_rate_halves_every_half_life_of_steps_taken():
    """Adam's step is the rate times a unit-scale direction: with a constant gradient its first
    update has size rate (per parameter), and one half-life later half of it."""
    opt = tr._optimizer(TINY.replace(learning_rate=1e-2, lr_half_life=10))
    params = {"w": jnp.ones(3)}
    state = opt.init(params)
    sizes = []
    for _ in range(21):
        updates, state = opt.update({"w": jnp.full(3, 0.5)}, state, params)
        sizes.append(float(jnp.abs(updates["w"][0])))
    np.testing.assert_allclose(sizes[0], 1e-2, rtol=1e-3)
    np.testing.assert_allclose(sizes[10], 0.5e-2, rtol=1e-3)
    np.testing.assert_allclose(sizes[20], 0.25e-2, rtol=1e-3)
    constant = tr._optimizer(TINY.replace(learning_rate=1e-2))
    state = constant.init(params)
    for _ in range(11):
        u, state = constant.update({"w": jnp.full(3, 0.5)}, state, params)
    np.testing.assert_allclose(float(jnp.abs(u["w"][0])), 1e-2, rtol=1e-3)  # no half-life: held


@pytest.mark.slow
def test_training_resumes_exactly(tmp_path):
    p = dubins_disk()
    straight = train(p, TINY, progress=False)
    first = train(p, TINY.replace(steps=2), checkpoint_dir=tmp_path, progress=False)
    assert first.step == 2  # an interrupted run: steps 0-1 done
    resumed = train(p, TINY, checkpoint_dir=tmp_path, progress=False)
    assert resumed.step == 6 and resumed.finished
    for a, b in zip(jax.tree.leaves(straight.value_function.network), jax.tree.leaves(resumed.value_function.network),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    assert resumed.history[:, 0].tolist() == [2, 4, 6]
    assert [f.name for f in tmp_path.iterdir()] == [tr.checkpoint_path(tmp_path, p, TINY).name]  # no temp files
    # a damaged checkpoint is reported, not used
    path = tr.checkpoint_path(tmp_path, p, TINY)
    path.write_bytes(path.read_bytes()[:-50])
    with pytest.raises(ValueFunctionFileError):
        tr.load_checkpoint(path, p, TINY)


@pytest.mark.slow  # a second training program (the exact form trains in the fast loop)
def test_additive_form_trains_with_the_boundary_loss():
    p = dubins_disk()
    res = train(p, TINY.replace(form="additive", steps=4), progress=False)
    assert res.value_function.form == "additive" and np.all(np.isfinite(res.history[:, 1]))


@pytest.mark.slow  # 8 s on 2 cores: past the fast loop's budget of 3 s a test
def test_save_and_load_with_fingerprint(tmp_path, neural_dubins_vf):
    problem, _ = neural_dubins_vf
    res = train(problem, TINY, progress=False)
    vf = res.value_function.with_level(-0.01)
    path = nio.save(vf, tmp_path / "vf.npz")
    back = nio.load(path, problem, expected_fingerprint=tr.fingerprint(problem, TINY))
    x = np.random.default_rng(2).uniform(problem.lo, problem.hi, (20, 3)).astype(np.float32)
    np.testing.assert_array_equal(back.value(x, 0.3), vf.value(x, 0.3))
    assert back.metadata["training"]["steps"] == 6 and float(back.level) == pytest.approx(-0.01)
    with pytest.raises(ValueFunctionFileError, match="another problem"):
        nio.load(path, dubins_disk(radius=0.3))
    with pytest.raises(ValueFunctionFileError, match="fingerprint"):
        nio.load(path, problem, expected_fingerprint="0" * 64)
    raw = path.read_bytes()
    header_at = raw.index(b'"final_loss": ') + len(b'"final_loss": ')  # a digit of the recorded loss
    for where in (header_at, raw.index(b"w0.npy") + 200, len(raw) - 10):  # header, weights, zip directory
        data = bytearray(raw)
        data[where] = ord("7") if data[where] != ord("7") else ord("3")
        (tmp_path / "bad.npz").write_bytes(bytes(data))
        with pytest.raises(ValueFunctionFileError):
            nio.load(tmp_path / "bad.npz", problem)


def test_archive_checks_kind_and_both_checksums(tmp_path):
    arrays = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.ones(4)}
    path = rio.write_archive(tmp_path / "x.npz", {"format": 1, "kind": "neural", "note": "abc"}, arrays)
    header, back = rio.read_archive(path, "neural", "test file")
    assert header["note"] == "abc" and header["header_sha256"] == rio.header_digest(header)
    np.testing.assert_array_equal(back["a"], arrays["a"])
    assert [f.name for f in tmp_path.iterdir()] == ["x.npz"]  # written atomically: no temp file left
    with pytest.raises(ValueFunctionFileError, match="not a format-1 neural-checkpoint"):
        rio.read_archive(path, "neural-checkpoint", "test file")
    with pytest.raises(ValueFunctionFileError, match="no test file"):
        rio.read_archive(tmp_path / "missing.npz", "neural", "test file")
    with pytest.raises(ValueError, match="header"):
        rio.write_archive(tmp_path / "y.npz", {}, {"header": np.zeros(1)})

    def rewrite(header, arrays, name):  # an archive with a hand-made header: no digests recomputed
        import io as _io

        buf = _io.BytesIO()
        np.savez(buf, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)
        (tmp_path / name).write_bytes(buf.getvalue())
        return tmp_path / name

    edited = rewrite({**header, "note": "abd"}, arrays, "edited.npz")  # header changed, digest not
    with pytest.raises(ValueFunctionFileError, match="checksum"):
        rio.read_archive(edited, "neural", "test file", require_header_digest=False)
    swapped = rewrite(header, {**arrays, "b": np.zeros(4)}, "swapped.npz")  # arrays changed
    with pytest.raises(ValueFunctionFileError, match="checksum"):
        rio.read_archive(swapped, "neural", "test file")
    old = rewrite({k: v for k, v in header.items() if k != "header_sha256"}, arrays, "old.npz")
    with pytest.raises(ValueFunctionFileError, match="checksum"):
        rio.read_archive(old, "neural", "test file")  # value files must carry the header digest
    assert rio.read_archive(old, "neural", "test file", require_header_digest=False)[0]["note"] == "abc"


def test_rocket_report_error_analysis_and_slice_picture():
    from hjgym.boards.rocket import _error_analysis, slice_picture
    from hjgym.reach.neural.verification import Scenarios

    x = np.zeros((5, 6), np.float32)
    x[:, 0] = [100.0, -80.0, 10.0, 30.0, 140.0]  # y
    x[:, 1] = [40.0, 60.0, 90.0, 50.0, 20.0]  # z
    x[:, 3], x[:, 4] = [30.0, 0.0, 3.0, 0.0, 0.0], [40.0, 50.0, 4.0, 0.0, 0.0]  # speeds 50, 50, 5, 0, 0
    values = np.array([-3.0, -1.0, -2.0, 4.0, 5.0], np.float32)  # learned set: the first three
    costs = np.array([2.0, 1.0, -1.0, -0.5, 3.0], np.float32)  # the first two fail, the fourth lands
    e = _error_analysis(Scenarios(x, values, costs, "liveness", 0.0, 0.002, 0, 1.0, 0.0))
    assert e["violations_in_learned_set"] == 2 and e["learned"] == 3
    assert e["share_of_learned_set_failing"] == pytest.approx(2 / 3) and e["lowest_violating_value"] == -3.0
    assert e["violating_median"] == pytest.approx({"speed": 50.0, "abs_y": 90.0, "z": 50.0})
    assert e["correct_median"] == pytest.approx({"speed": 5.0, "abs_y": 10.0, "z": 90.0})
    assert e["outside_learned_set_landing"] == pytest.approx(0.5)
    picture = slice_picture({"y": [-5.0, 0.0, 5.0], "z": [10.0, 15.0],
                             "V": [[-1.0, -1.0, 1.0], [1.0, -1.0, 1.0]],
                             "rollout_cost": [[-1.0, 2.0, -1.0], [1.0, -1.0, 1.0]]})
    assert picture.splitlines()[2:] == ["   15 |  + ", "   10 | +x."]  # top row first


def test_max_violations_is_the_binomial_bound():
    from scipy.stats import binom

    k = max_violations(10_000, 1e-2, 1e-6)
    assert binom.cdf(k, 10_000, 1e-2) <= 1e-6 < binom.cdf(k + 1, 10_000, 1e-2)
    assert max_violations(100, 1e-3, 1e-6) == -1  # (1 - eps)^N > beta: too few samples


def _constant_rate_vf(problem, rate):
    """V = l - rate (T - t): with unit-speed simple motion towards a disk this is the true
    value for rate = 1 (outside the disk's shadow), too optimistic for rate > 1."""
    vf = initial_value_function(problem, TINY.replace(value_scale=1.0))
    net = vf.network
    weights = tuple(jnp.zeros_like(w) for w in net.weights)
    biases = tuple(jnp.zeros_like(b) for b in net.biases[:-1]) + (jnp.full((1,), -rate, jnp.float32),)
    return vf.with_network(SineNetwork(weights, biases, net.w0))


@pytest.fixture(scope="module")
def disk_reach_problem():
    return NeuralProblem("disk_reach", SimpleMotion(), Sphere((0.0, 0.0), 0.2, dims=(0, 1)),
                         lo=(-2.0, -2.0), hi=(2.0, 2.0), horizon=1.0, mode="liveness")


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_verification_shrinks_an_optimistic_reach_set(disk_reach_problem):
    vf = _constant_rate_vf(disk_reach_problem, 1.2)  # claims {|x| <= 1.4}; the truth is {|x| <= 1.2}
    rep = verify(vf, disk_reach_problem.dynamics, 20_000, epsilon=1e-2, beta=1e-6, dt=0.01, batch_size=4096)
    assert rep.violations_at_zero > rep.max_violations >= 0
    assert rep.violations_at_delta <= rep.max_violations
    assert -0.2 - 1e-3 < rep.delta < -0.15  # back to about {|x| <= 1.2}
    assert rep.verified_fraction < rep.learned_fraction
    assert rep.verified_fraction == pytest.approx(math.pi * 1.2 ** 2 / 16, abs=0.02)
    json.dumps(rep.to_dict())
    assert "delta" in rep.summary()
    # the verified level is what a filter then sees
    level = vf.with_level(rep.delta)
    x = jnp.asarray([[1.19, 0.0], [1.3, 0.0]])
    assert np.asarray(level.value(x) <= 0).tolist() == [True, False]


def test_verification_keeps_a_correct_reach_set(disk_reach_problem):
    vf = _constant_rate_vf(disk_reach_problem, 0.9)  # conservative: {|x| <= 1.1}
    rep = verify(vf, disk_reach_problem.dynamics, 5_000, epsilon=1e-2, beta=1e-6, dt=0.01, batch_size=4096)
    assert rep.delta == 0.0 and rep.violations_at_zero == 0
    assert rep.verified_fraction == pytest.approx(rep.learned_fraction)


def test_verification_of_a_safe_set_raises_the_level(neural_dubins_vf):
    problem, _ = neural_dubins_vf
    vf = _constant_rate_vf(problem, 0.0)  # V = l: claims every state outside the disk is safe
    rep = verify(vf, problem.dynamics, 4_000, epsilon=2e-2, beta=1e-6, batch_size=4096)
    assert rep.mode == "safety" and rep.delta > 0 and rep.violations_at_delta <= rep.max_violations
    with pytest.raises(ValueError, match="need at least"):
        verify(vf, problem.dynamics, 10, epsilon=1e-3, beta=1e-9)


@pytest.mark.slow  # the fast loop keeps this module's cheaper checks
def test_rocket_problem_and_scale():
    p = rocket()
    assert p.state_dim == 6 and p.angle_dims == (2,) and p.mode == "liveness"
    x = jnp.asarray([[0.0, 10.0, 0, 0, 0, 0], [30.0, 10.0, 0, 0, 0, 0], [0.0, -1.0, 0, 0, 0, 0]])
    np.testing.assert_allclose(jax.vmap(p.target)(x), [-10.0, 10.0, 1.0])
    vf = initial_value_function(p, TINY)
    assert vf.network.in_dim == 8 and 50 < vf.value_scale < 200
    # verified on the paper's start states (z >= 10), trained on a box whose floor branch -z of l is
    # the maximum somewhere (z < 0): trained on z >= 10 alone, the network learned a floorless pad
    (vlo, vhi) = p.verification_box
    assert vlo == (-150.0, 10.0, -math.pi, -200.0, -200.0, -10.0) and vhi == p.hi
    assert p.lo[1] < 0.0 < vlo[1] and p.lo[:1] + p.lo[2:] == vlo[:1] + vlo[2:]
    below = jnp.asarray([0.0, 0.5 * p.lo[1], 0, 0, 0, 0])
    assert float(p.target(below)) == pytest.approx(-0.5 * p.lo[1])  # -z is the max of l there


def test_shipped_rocket_value_function():
    from hjgym.problems.shipped import shipped_value_function

    vf = shipped_value_function("rocket")
    raw = shipped_value_function("rocket", verified=False)
    meta = vf.metadata
    assert float(vf.level) == pytest.approx(meta["verification"]["delta"]) and float(raw.level) == 0.0
    assert meta["training"]["finished"] and meta["problem"] == "rocket"
    x = jnp.asarray([[0.0, 10.0, 0, 0, 0, 0], [140.0, 140.0, 0, 0, 0, 0]])
    v = np.asarray(raw.value(x))
    assert v[0] < 0 < v[1]  # on the pad: reachable; far up at the corner at rest: not
    assert np.all(np.isfinite(np.asarray(raw.gradient(x)))) and raw.time_derivative(x, 0.5).shape == (2,)
    # the committed checkpoint belongs to the preset config (so the CLI resumes from it)
    from hjgym.problems.neural import ROCKET_CONFIG
    from hjgym.problems.shipped import WEIGHTS_DIR

    assert tr.checkpoint_path(WEIGHTS_DIR / "checkpoints", rocket(), ROCKET_CONFIG).exists()
    # ... on every CPU: the preset pins its value scale, so the fingerprint holds no float32 mean
    assert ROCKET_CONFIG.value_scale is not None
    assert tr.resolve_config(rocket(), ROCKET_CONFIG) == ROCKET_CONFIG


def test_auto_value_scale_is_rounded():
    """The automatic value scale keys checkpoints: it is rounded (3 significant digits), so one
    ulp of a float32 mean on another CPU does not change a run's fingerprint."""
    from hjgym.reach.neural.config import auto_value_scale

    s = auto_value_scale(rocket())
    assert s == float(f"{s:.3g}") and 50 < s < 200


@pytest.mark.slow
def test_train_value_cli_passes_speed_and_precision_settings(tmp_path):
    """`hjgym train-value` with --chunk/--streams/--backward-precision: the run uses them, the
    precision is part of the fingerprint, the speed settings are not, and the saved file loads."""
    import json

    from hjgym.cli import main
    from hjgym.reach.neural import io as nio

    common = ["train-value", "dubins_disk", "--width", "16", "--batch", "256", "--steps", "4", "--pretrain-steps", "1",
              "--curriculum-steps", "2", "--chunk", "64", "--quiet", "--checkpoint-dir", str(tmp_path / "ck"),
              "--cpu-devices", "1"]  # this process's JAX: one CPU device, whichever test starts it
    runs = {}
    for name, extra in [("bf16", ["--streams", "2", "--backward-precision", "bfloat16"]), ("f32", ["--streams", "4"]),
                        ("f32-1", ["--streams", "1", "--no-resume"])]:
        out, report = tmp_path / f"{name}.npz", tmp_path / f"{name}.json"
        assert main(common + extra + ["--out", str(out), "--report", str(report)]) == 0
        runs[name] = json.loads(report.read_text())
        loaded = nio.load(out, dubins_disk(), expected_fingerprint=runs[name]["fingerprint"])
        assert loaded.network.width == 16
    assert runs["bf16"]["config"]["backward_precision"] == "bfloat16" and runs["bf16"]["config"]["streams"] == 2
    assert runs["bf16"]["fingerprint"] != runs["f32"]["fingerprint"] == runs["f32-1"]["fingerprint"]
    assert runs["f32"]["config"]["chunk_size"] == 64 and runs["f32"]["finished"]


_TWO_DEVICES = r"""
import json, sys
import jax
import jax.numpy as jnp
import numpy as np
import hjgym.envs, hjgym.filters, hjgym.metrics, hjgym.wrappers  # importing hjgym does not start JAX
from hjgym.reach.neural import TrainConfig, train
from hjgym.reach.neural import training as tr
from hjgym.problems.neural import dubins_disk
jax.config.update("jax_num_cpu_devices", 2)  # so this still may

problem = dubins_disk()
cfg = tr.resolve_config(problem, TrainConfig(width=16, depth=2, batch_size=4096, steps=3, pretrain_steps=1,
                                             curriculum_steps=2, learning_rate=1e-3))
out = {"resolved": [cfg.resolved_devices(), cfg.resolved_chunk(), cfg.resolved_streams()],
       "one": [cfg.replace(devices=1).resolved_devices(), cfg.replace(devices=1).resolved_streams()],
       "small": cfg.replace(batch_size=2048).resolved_devices(),
       "wide": [cfg.replace(width=w, batch_size=16384).resolved_chunk() for w in (128, 256, 512)]}
vf = tr.initial_value_function(problem, cfg)
x, t, boundary = tr.sample_batch(tr._keys(cfg.seed)[1], 2, problem, cfg)
grads = {}
for n in (1, 2):
    loss, g = jax.jit(tr._batch_gradient(cfg.replace(devices=n)))(vf, problem.dynamics, x, t, boundary)
    grads[n] = (float(loss), [np.asarray(a) for a in jax.tree.leaves(g)])
out["loss"] = [grads[1][0], grads[2][0]]
out["grad_rel_err"] = max(float(np.linalg.norm(a - b) / np.linalg.norm(b)) for a, b in zip(grads[2][1], grads[1][1]))
result = train(problem, cfg, progress=False)
leaf = jax.tree.leaves(result.value_function.network)[0]
out["devices_after"] = len(leaf.sharding.device_set)
out["value"] = float(result.value_function.value(jnp.zeros(3), 0.0))  # usable beside device-0 arrays
print(json.dumps(out))
"""


@pytest.mark.slow
def test_batch_split_across_two_cpu_devices(tmp_path):
    """Data-parallel training in a process with two CPU devices: each device's share gives the
    same loss and gradient as one device (float summation order aside), the defaults split a
    4096-state batch in two with one chunk stream each (chunks sized by the width), and the
    trained value function comes back on one device. The devices are asked for after importing
    hjgym's modules, which must not start JAX. Then `hjgym train-value --cpu-devices 2` reports
    the split."""
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-c", _TWO_DEVICES], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["resolved"] == [2, 2048, 1] and out["one"] == [1, 2] and out["small"] == 1
    assert out["wide"] == [1024, 512, 256]  # 512 KB of float32 activations per layer and chunk
    assert out["loss"][0] == pytest.approx(out["loss"][1], rel=1e-6)
    assert out["grad_rel_err"] < 1e-5
    assert out["devices_after"] == 1 and math.isfinite(out["value"])
    cli = subprocess.run([sys.executable, "-m", "hjgym.cli", "train-value", "dubins_disk", "--cpu-devices", "2",
                          "--width", "16", "--steps", "2", "--pretrain-steps", "1", "--curriculum-steps", "1",
                          "--quiet", "--checkpoint-dir", str(tmp_path), "--out", str(tmp_path / "v.npz")],
                         capture_output=True, text=True, timeout=300)
    assert cli.returncode == 0, cli.stderr[-3000:]
    assert "the batch split across 2 device(s), chunks of 2048, 1 at a time" in cli.stdout


@pytest.mark.slow  # 7 s on 2 cores: past the fast loop's budget of 3 s a test
def test_out_of_domain_policies_of_the_neural_value_function():
    """The grid value functions' out_of_domain choice, for the network: extrapolate (the default,
    what training uses), clamp to the box, or raise."""
    from hjgym.problems.shipped import shipped_value_function

    vf = shipped_value_function("rocket")
    assert vf.out_of_domain == "extrapolate"
    beyond = np.array([60.0, 70.0, 0.3, 250.0, 0.0, 0.0], np.float32)  # vy = 250 > the trained 200
    at_edge = np.array([60.0, 70.0, 0.3, 200.0, 0.0, 0.0], np.float32)
    clamp = vf.with_options(out_of_domain="clamp")
    assert float(clamp.value(beyond)) == pytest.approx(float(vf.value(at_edge)), abs=1e-4)
    assert float(clamp.value(beyond)) != pytest.approx(float(vf.value(beyond)), abs=1e-3)
    np.testing.assert_allclose(np.asarray(clamp.gradient(at_edge)), np.asarray(vf.gradient(at_edge)), atol=1e-4)
    strict = vf.with_options(out_of_domain="error")
    assert np.isfinite(float(strict.value(at_edge)))
    with pytest.raises(Exception, match="outside the neural value function's domain"):
        jax.block_until_ready(strict.value(beyond))
    with pytest.raises(ValueError, match="unknown out_of_domain policy 'wrap'"):
        vf.with_options(out_of_domain="wrap")


def _constant_offset(vf, offset):
    """The value function V = l + offset (the exact form at t = 0: the network outputs the
    constant offset / (T s))."""
    import equinox as eqx

    net = vf.network
    weights = net.weights[:-1] + (jnp.zeros_like(net.weights[-1]),)
    biases = net.biases[:-1] + (jnp.full_like(net.biases[-1], offset / (vf.horizon * vf.value_scale)),)
    return vf.with_network(eqx.tree_at(lambda n: (n.weights, n.biases), net, (weights, biases)))


@pytest.mark.slow  # 5 s on 2 cores: past the fast loop's budget of 3 s a test
def test_impossible_values_are_values_no_value_function_of_l_can_have():
    """min l <= V <= l for every value function of l: V = l passes, V = l + 0.1 lies above l
    everywhere, and V = l - (the range of l) lies below min l wherever l is below its mean."""
    from hjgym.reach.neural.verification import impossible_values

    p = dubins_disk()
    vf = initial_value_function(p, TINY)
    exact = impossible_values(_constant_offset(vf, 0.0), 4096)
    assert exact["below_min_l"] == 0.0 and exact["above_l"] == 0.0
    assert -0.25 <= exact["min_l"] < -0.2  # sampled: an upper bound of min l = -0.25, which lies in the box
    above = impossible_values(_constant_offset(vf, 0.1), 4096)
    assert above["above_l"] == 1.0 and above["below_min_l"] == 0.0
    # V = l - 1: below min l = -0.25 exactly where l < 0.75, i.e. |(x, y)| < 1: pi / 4 of the box
    below = impossible_values(_constant_offset(vf, -1.0), 20000)
    assert below["below_min_l"] == pytest.approx(math.pi / 4, abs=0.02) and below["above_l"] == 0.0
    assert below["learned_below_min_l"] == 0.0  # safety's learned set {V > 0}: l > 1, never below min l


def test_training_logs_the_impossible_values_and_records_them():
    result = train(dubins_disk(), TINY.replace(log_every=2), progress=False)
    assert result.checks[:, 0].tolist() == [2, 4, 6]
    assert np.all((result.checks[:, 1:] >= 0) & (result.checks[:, 1:] <= 1))
    record = result.value_function.metadata["training"]["impossible_values"]
    assert record["below_min_l"] == pytest.approx(result.checks[-1, 1])
    assert record["above_l"] == pytest.approx(result.checks[-1, 2])


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_verification_samples_the_verification_box_inside_the_training_box():
    """A problem trained on a larger box than the one it is verified on: verification draws its
    states in the verification box; the box is not part of the network's fingerprint."""
    from hjgym.reach.neural.verification import sample_scenarios

    base = dubins_disk()
    p = NeuralProblem(base.name, base.dynamics, base.target, lo=(-1.5, -1.5, -math.pi), hi=(1.5, 1.5, math.pi),
                      horizon=base.horizon, mode=base.mode, verify_lo=base.lo, verify_hi=base.hi)
    assert p.verification_box == (base.lo, base.hi) and base.verification_box == (base.lo, base.hi)
    elsewhere = NeuralProblem(p.name, p.dynamics, p.target, lo=p.lo, hi=p.hi, horizon=p.horizon, mode=p.mode)
    assert tr.fingerprint(p, TINY) == tr.fingerprint(elsewhere, TINY) != tr.fingerprint(base, TINY)
    vf = initial_value_function(p, TINY)
    assert np.allclose(np.asarray(vf.lo), p.lo)  # the network is normalised by the training box
    sc = sample_scenarios(vf, p.dynamics, 500, dt=0.05, box=p.verification_box)
    assert np.all(np.abs(sc.states[:, :2]) <= 1.0) and np.abs(sc.states[:, :2]).max() > 0.9
    assert sc.box_lo == base.lo and sc.domain_volume == pytest.approx(base.volume())
    assert np.abs(sample_scenarios(vf, p.dynamics, 500, dt=0.05).states[:, :2]).max() > 1.1  # the training box
    with pytest.raises(ValueError, match="inside the network's training box"):
        sample_scenarios(vf, p.dynamics, 10, box=((-2.0, -1.0, -math.pi), (1.0, 1.0, math.pi)))
    with pytest.raises(ValueError, match="inside the training box"):
        NeuralProblem("bad", base.dynamics, base.target, lo=base.lo, hi=base.hi, horizon=1.0, mode="safety",
                      verify_lo=(-2.0, -1.0, -math.pi), verify_hi=base.hi)
    with pytest.raises(ValueError, match="both verify_lo and verify_hi"):
        NeuralProblem("bad", base.dynamics, base.target, lo=base.lo, hi=base.hi, horizon=1.0, mode="safety",
                      verify_lo=base.lo)


def test_rocket_report_says_which_box_is_which_and_the_impossible_values():
    from hjgym.boards.rocket import _boxes_and_checks

    train_box = [[-150.0, -100.0, -3.1416, -200.0, -200.0, -10.0], [150.0, 150.0, 3.1416, 200.0, 200.0, 10.0]]
    verify_box = [[-150.0, 10.0, -3.1416, -200.0, -200.0, -10.0], train_box[1]]
    record = {"boxes": {"training": train_box, "verification": verify_box},
              "impossible_values": {"n_samples": 50000, "t": 0.0, "below_min_l": 0.275, "min_l": -9.98,
                                    "learned_below_min_l": 0.66, "above_l": 0.075}}
    text = "\n".join(_boxes_and_checks(record))
    assert "Training box" in text and "z in [-100, 150]" in text and "z in [10, 150]" in text
    assert "27.5% have V < min l = -9.98 (66.0% of the learned set) and 7.5% have V > l" in text
    record["boxes"]["verification"] = train_box
    assert "Verification box (the start states, where scenarios are drawn): the same box." in "\n".join(
        _boxes_and_checks(record))
    assert _boxes_and_checks({}) == []  # records written before these were kept
    record = {"verification": [{"beta": 1e-10, "epsilon": 1e-3, "n_samples": 100000, "max_violations": 55,
                                "delta": -2.5, "verified_fraction": 0.0014}],
              "conditional": {"delta": -4.25, "set_fraction": 0.0009, "beta": 1e-16, "epsilon": 1e-3,
                              "n_samples": 36825, "rounds": 3, "violations_per_round": [40, 2, 0]}}
    text = "\n".join(_boxes_and_checks(record))
    assert "| delta = -2.500, the set holds 0.14% of the box |" in text
    assert "N = 36,825 drawn inside the set, no violation allowed; 3 round(s), violations [40, 2, 0]) | " \
           "delta = -4.250, the set holds 0.09% of the box |" in text


def test_auto_backward_precision_is_chosen_by_the_hardware(monkeypatch):
    """"auto" is bfloat16 with AMX (or a GPU), float32 without; it is resolved before the run is
    fingerprinted, so an auto run is the same run as one that names the precision it got."""
    import hjgym._machine as machine
    from hjgym.reach.neural import config as cfg

    p = dubins_disk()
    auto = TINY.replace(backward_precision="auto")
    for flags, want in [(("avx2",), "float32"), (("avx2", "avx512f", "amx_bf16", "amx_tile"), "bfloat16")]:
        monkeypatch.setattr(machine, "cpu_flags", lambda flags=flags: flags)
        assert cfg.preferred_backward_precision() == want
        assert tr.resolve_config(p, auto).backward_precision == want
        assert tr.fingerprint(p, auto) == tr.fingerprint(p, TINY.replace(backward_precision=want))
    with pytest.raises(ValueError, match="unknown backward precision 'half'"):
        TrainConfig(backward_precision="half")


@pytest.mark.slow  # 3 s on 2 cores: past the fast loop's budget of 3 s a test
def test_conditional_certificate_draws_inside_the_set_and_allows_no_violation(disk_reach_problem):
    """The verification code's certificate: N = ceil(log beta / log(1 - eps)) states drawn inside
    the set, zero violations. An optimistic reach set (claims |x| <= 1.4, the truth is 1.2) is
    shrunk until a fresh sample has no violation; a conservative one is certified as it is."""
    from hjgym.reach.neural.verification import conditional_certificate

    dyn = disk_reach_problem.dynamics
    optimistic = conditional_certificate(_constant_rate_vf(disk_reach_problem, 1.2), dyn, epsilon=1e-2, beta=1e-3,
                                         dt=0.01, batch_size=4096)
    assert optimistic.n_samples == math.ceil(math.log(1e-3) / math.log(1 - 1e-2)) == 688
    assert optimistic.violations_per_round[0] > 0 and optimistic.violations_per_round[-1] == 0
    assert optimistic.rounds >= 2 and -0.2 - 1e-3 < optimistic.delta < -0.15  # back to about {|x| <= 1.2}
    assert optimistic.set_fraction == pytest.approx(math.pi * 1.2 ** 2 / 16, abs=0.03)
    conservative = conditional_certificate(_constant_rate_vf(disk_reach_problem, 0.9), dyn, epsilon=1e-2, beta=1e-3,
                                           dt=0.01, batch_size=4096)
    assert conservative.delta == 0.0 and conservative.rounds == 1 and conservative.violations_per_round == (0,)
    json.dumps(conservative.to_dict())
