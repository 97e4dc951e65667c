"""The small-batch C core (dhlearn._fastkin via dhlearn.kinematics.fast) against the torch kernels.

References are the torch path (``fast.disabled()``), itself checked against closed forms,
products of link transforms and autograd in test_kinematics.py; IK solutions are judged here
by the torch FK of the returned angles, independently of the solver's own error report.
"""

import copy
import math
import os
import pickle

import numpy as np
import pytest
import torch
import yaml

import dhlearn
from dhlearn.kinematics import fast, rotation_angle

FAST_TOL = 1e-12  # float64: C core vs torch kernels, every entry of T and J
FAST_TOL_F32 = 1e-5  # float32 results (both round to float32 from different arithmetic)
IK_POS_TOL = 1e-5  # m: the promise of robot.ik at its defaults
IK_ROT_TOL = 1e-5  # rad


@pytest.fixture(scope="module", autouse=True)
def _needs_core():
    if os.environ.get("DHLEARN_FASTKIN") == "0":
        pytest.skip("DHLEARN_FASTKIN=0 switches the C core off")
    if not fast.available():
        pytest.fail("dhlearn._fastkin is not built: run `pip install -e .` or `python setup.py build_ext --inplace`")


def _arm_yaml(tmp_path, convention: str, n: int, seed: int, tool: bool) -> dhlearn.Robot:
    """A random arm written as a robot YAML (the same file format users write)."""
    rng = np.random.default_rng(seed)
    joints = [dict(name=f"q{i}", alpha=float(rng.uniform(-3, 3)), a=float(rng.uniform(-0.3, 0.3)),
                   d=float(rng.uniform(-0.3, 0.3)), theta_offset=float(rng.uniform(-1, 1)),
                   lower=-2.5, upper=2.5, velocity=1.0) for i in range(n)]
    data = dict(name=f"rand_{convention}_{n}", convention=convention, joints=joints, home=[0.0] * n)
    if tool:
        data["tool"] = dict(xyz=[0.01, -0.02, 0.1], rpy=[0.3, -0.2, 1.0])
    path = tmp_path / f"{data['name']}.yaml"
    path.write_text(yaml.safe_dump(data))
    return dhlearn.load_robot(path)


@pytest.fixture(scope="module")
def arms(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("arms")
    paper_tool = yaml.safe_load(yaml.safe_dump(dict(name="paper6r_tool")))
    paper = dhlearn.load_robot("paper6r")
    # paper6r with a tool offset (a gripper 12 cm out, tilted)
    cfg = dict(name=paper_tool["name"], convention="modified", home=list(paper.config.home),
               joints=[dict(name=j.name, alpha=j.alpha, a=j.a, d=j.d, theta_offset=j.theta_offset,
                            lower=j.lower, upper=j.upper, velocity=j.velocity) for j in paper.config.joints],
               tool=dict(xyz=[0.02, 0.0, 0.12], rpy=[0.0, 0.4, 0.2]))
    path = tmp / "paper6r_tool.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return {
        "paper6r": paper,
        "ur5": dhlearn.load_robot("ur5"),
        "paper6r_tool": dhlearn.load_robot(path),
        "rand_std7": _arm_yaml(tmp, "standard", 7, 1, tool=True),
        "rand_mod3": _arm_yaml(tmp, "modified", 3, 2, tool=False),
    }


class _Spy:
    """Counts calls into the C core (so a test knows which path answered)."""

    def __init__(self, monkeypatch):
        self.kin = self.ik = 0
        ext = fast._load()
        real_kin, real_ik = ext.kin, ext.ik

        class Proxy:
            def __getattr__(_, name):
                return getattr(ext, name)

            def kin(_, *a):
                self.kin += 1
                return real_kin(*a)

            def ik(_, *a):
                self.ik += 1
                return real_ik(*a)

        monkeypatch.setattr(fast, "_ext", Proxy())


# ---------------------------------------------------------------------------- FK and Jacobian

@pytest.mark.parametrize("name", ["paper6r", "ur5", "paper6r_tool", "rand_std7", "rand_mod3"])
def test_fk_and_jacobian_equal_torch_kernels(arms, name, monkeypatch):
    robot = arms[name]
    spy = _Spy(monkeypatch)
    g = torch.Generator().manual_seed(7)
    for shape in [(), (1,), (37,), (2, 3)]:
        q = robot.random_q(shape, g)
        T, J = robot.fk(q), robot.jacobian(q)
        T2, J2 = robot.fk_and_jacobian(q)
        with fast.disabled():
            Tt, Jt = robot.fk(q), robot.jacobian(q)
        assert T.shape == Tt.shape == shape + (4, 4) and J.shape == Jt.shape == shape + (6, robot.n_joints)
        assert T.dtype == J.dtype == torch.float64
        for a, b in ((T, Tt), (J, Jt), (T2, Tt), (J2, Jt)):
            assert (a - b).abs().max() <= FAST_TOL
        # float32 in, float32 out
        T32, J32 = robot.fk_and_jacobian(q.float())
        assert T32.dtype == J32.dtype == torch.float32
        assert (T32.double() - Tt).abs().max() <= FAST_TOL_F32 and (J32.double() - Jt).abs().max() <= FAST_TOL_F32
    assert spy.kin == 4 * 4  # every call above except the disabled ones went to the C core
    # not contiguous: same numbers
    q = robot.random_q(8, g)[::2]
    assert not q.is_contiguous()
    with fast.disabled():
        Tt = robot.fk(q)
    assert (robot.fk(q) - Tt).abs().max() <= FAST_TOL


def test_large_batches_all_frames_and_bad_shapes_stay_on_torch(arms, monkeypatch):
    robot = arms["paper6r"]
    spy = _Spy(monkeypatch)
    q = robot.random_q(fast.MAX_FK_BATCH + 1, torch.Generator().manual_seed(0))
    robot.fk(q)
    robot.fk(q[:3], all_frames=True)
    assert spy.kin == 0
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        robot.fk(torch.zeros(5, dtype=torch.float64))
    with pytest.raises(TypeError, match="torch.Tensor"):
        robot.fk(np.zeros(6))


def test_gradients_stay_on_torch(arms, monkeypatch):
    robot = arms["paper6r"]
    spy = _Spy(monkeypatch)
    q = robot.random_q(2, torch.Generator().manual_seed(1)).requires_grad_(True)
    robot.fk(q)[..., :3, 3].sum().backward()
    assert spy.kin == 0 and q.grad is not None and bool(q.grad.abs().sum() > 0)
    with torch.no_grad():  # no graph recorded: the C core may answer
        robot.fk(q)
    assert spy.kin == 1
    # learnable DH parameters: gradients reach them, through torch
    learn = dhlearn.load_robot("paper6r", learnable=True)
    learn.fk(q.detach())[..., :3, 3].sum().backward()
    assert learn.d.grad is not None and spy.kin == 1
    # a buffer that asks for gradients (requires_grad_ does not change its version)
    r = dhlearn.load_robot("paper6r")
    r.T_last_tool.requires_grad_(True)
    r.fk(q.detach())[..., :3, 3].sum().backward()
    assert r.T_last_tool.grad is not None and spy.kin == 1
    # tracing (ONNX export records the torch ops)
    traced = torch.jit.trace(lambda x: robot.fk(x), (q.detach(),), check_trace=False)
    assert spy.kin == 1 and torch.allclose(traced(q.detach()), robot.fk(q.detach()), atol=FAST_TOL)


def test_parameter_edits_are_never_missed(arms):
    robot = dhlearn.load_robot("paper6r")
    q = robot.random_q(3, torch.Generator().manual_seed(2))

    def agree():
        with fast.disabled():
            ref = robot.fk(q)
        return float((robot.fk(q) - ref).abs().max())

    assert agree() <= FAST_TOL
    T0 = robot.fk(q).clone()
    with torch.no_grad():
        robot.d[1] += 0.01  # in place (bumps _version)
    assert agree() <= FAST_TOL and float((robot.fk(q) - T0).abs().max()) > 1e-3
    robot.a.data.add_(0.002)  # through .data (no version bump)
    assert agree() <= FAST_TOL
    robot.theta_offset.numpy()[2] = 0.3  # through a numpy view
    assert agree() <= FAST_TOL
    robot.T_last_tool.data = robot.T_last_tool.clone()  # new storage
    with torch.no_grad():
        robot.T_last_tool[2, 3] = 0.05
    assert agree() <= FAST_TOL
    robot.float()  # float32 buffers
    assert agree() <= 1e-6
    robot.double()
    assert agree() <= FAST_TOL
    # copies and pickles carry no C pointer
    for clone in (copy.deepcopy(robot), pickle.loads(pickle.dumps(robot))):
        with fast.disabled():
            ref = clone.fk(q)
        assert (clone.fk(q) - ref).abs().max() <= FAST_TOL


def test_torch_fallback_without_the_extension(arms, monkeypatch):
    robot = arms["ur5"]
    q = robot.random_q(4, torch.Generator().manual_seed(3))
    T_fast = robot.fk(q)
    goal = robot.fk(q[0])
    monkeypatch.setattr(fast, "_ext", False)  # as when dhlearn._fastkin is not importable
    assert not fast.available()
    assert (robot.fk(q) - T_fast).abs().max() <= FAST_TOL
    res = robot.ik(goal)
    assert bool(res.converged) and res.iterations.dtype == torch.int64


# ---------------------------------------------------------------------------- IK

def _check(robot, q, T_goal, pos_tol=IK_POS_TOL, rot_tol=IK_ROT_TOL):
    """Independent judgement: torch FK of the returned angles, and the limits."""
    with fast.disabled():
        T = robot.fk(q.double())
    pe = (T[..., :3, 3] - T_goal[..., :3, 3]).norm(dim=-1)
    re = rotation_angle(T_goal[..., :3, :3] @ T[..., :3, :3].transpose(-1, -2))
    return (pe <= pos_tol) & (re <= rot_tol) & robot.within_limits(q.double())


@pytest.mark.parametrize("name, n_goals", [("paper6r", 1000), ("ur5", 300), ("paper6r_tool", 300)])
def test_ik_one_goal_per_call_meets_the_tolerance(arms, name, n_goals, monkeypatch):
    robot = arms[name]
    g = torch.Generator().manual_seed(11)
    q_true = robot.random_q(n_goals, g)
    # a tenth of the goals come from configurations with a joint exactly at a limit
    k = n_goals // 10
    j = torch.randint(0, robot.n_joints, (k,), generator=g)
    at_hi = torch.rand(k, generator=g) < 0.5
    q_true[torch.arange(k), j] = torch.where(at_hi, robot.upper[j], robot.lower[j])
    with fast.disabled():
        T_goal = robot.fk(q_true)
    spy = _Spy(monkeypatch)
    ok = torch.zeros(n_goals, dtype=torch.bool)
    for i in range(n_goals):
        res = robot.ik(T_goal[i])
        assert res.q.shape == (robot.n_joints,) and res.converged.shape == ()
        ok[i] = bool(res.converged) and bool(_check(robot, res.q, T_goal[i]))
        assert float(res.pos_err) <= IK_POS_TOL or not bool(res.converged)
    assert spy.ik == n_goals
    assert int(ok.sum()) == n_goals, f"{n_goals - int(ok.sum())} of {n_goals} goals missed"


def test_ik_batch_types_and_agreement_with_torch(arms):
    robot = arms["paper6r"]
    g = torch.Generator().manual_seed(5)
    with fast.disabled():
        T_goal = robot.fk(robot.random_q((2, 25), g))
    fast_res = robot.ik(T_goal)
    with fast.disabled():
        torch_res = robot.ik(T_goal)
    for f, t in zip((fast_res.q, fast_res.converged, fast_res.pos_err, fast_res.rot_err, fast_res.iterations,
                     fast_res.seeds),
                    (torch_res.q, torch_res.converged, torch_res.pos_err, torch_res.rot_err, torch_res.iterations,
                     torch_res.seeds)):
        assert f.shape == t.shape and f.dtype == t.dtype
    # both meet the promise on every goal (they may pick different branches)
    assert bool(fast_res.converged.all()) and bool(torch_res.converged.all())
    assert bool(_check(robot, fast_res.q, T_goal).all()) and bool(_check(robot, torch_res.q, T_goal).all())
    # the error each reports is the error of what it returns
    assert torch.allclose(fast_res.pos_err, (robot.fk(fast_res.q)[..., :3, 3] - T_goal[..., :3, 3]).norm(dim=-1),
                          atol=1e-12)
    # float32 targets: float32 results, still within tolerance (judged in float64)
    res32 = robot.ik(T_goal[0].float())
    assert res32.q.dtype == res32.pos_err.dtype == torch.float32
    assert bool(res32.converged.all()) and bool(_check(robot, res32.q, T_goal[0]).all())
    # positions only
    resp = robot.ik(T_goal[0, :10, :3, 3])
    assert resp.q.shape == (10, 6) and bool(resp.converged.all()) and bool((resp.rot_err == 0).all())
    with fast.disabled():
        p = robot.fk(resp.q)[..., :3, 3]
    assert float((p - T_goal[0, :10, :3, 3]).norm(dim=-1).max()) <= IK_POS_TOL


def test_ik_seeds_are_explicit_and_deterministic(arms):
    robot = arms["ur5"]
    with fast.disabled():
        T_goal = robot.fk(robot.random_q(20, torch.Generator().manual_seed(8)))
    a, b = robot.ik(T_goal, seed=3), robot.ik(T_goal, seed=3)
    assert torch.equal(a.q, b.q)
    c = robot.ik(T_goal, generator=torch.Generator().manual_seed(9))
    d = robot.ik(T_goal, generator=torch.Generator().manual_seed(9))
    assert torch.equal(c.q, d.q) and bool(c.converged.all())
    # the global generator is used only when asked (seed=None), and then it is drawn from
    torch.manual_seed(0)
    state = torch.get_rng_state()
    robot.ik(T_goal[0])
    assert torch.equal(torch.get_rng_state(), state)
    robot.ik(T_goal[0], seed=None)
    assert not torch.equal(torch.get_rng_state(), state)


def test_ik_warm_start_and_limits(arms):
    robot = arms["paper6r"]
    q = torch.tensor([0.3, -1.0, -0.5, 0.8, 1.0, -0.4], dtype=torch.float64)
    T = robot.fk(q)
    res = robot.ik(T, q0=q + 1e-3)  # a warm start next to the answer: one seed, a few steps
    assert bool(res.converged) and int(res.seeds) == 1 and (res.q - q).abs().max() < 1e-6
    # a warm start outside the limits is allowed; the answer is inside
    res = robot.ik(T, q0=robot.upper + 1.0)
    assert bool(res.converged) and bool(robot.within_limits(res.q))
    # one warm start per goal
    qs = robot.random_q(3, torch.Generator().manual_seed(6))
    res = robot.ik(robot.fk(qs), q0=qs + 1e-4)
    assert bool(res.converged.all()) and bool((res.seeds == 1).all()) and (res.q - qs).abs().max() < 1e-6


def test_ik_unreachable_and_bad_targets(arms, monkeypatch):
    robot = arms["paper6r"]
    spy = _Spy(monkeypatch)
    far = torch.eye(4, dtype=torch.float64)
    far[0, 3] = 2.0  # the arm reaches about 0.56 m
    res = robot.ik(far)
    assert not bool(res.converged) and bool(robot.within_limits(res.q)) and float(res.pos_err) > 1.0
    assert spy.ik == 1
    with fast.disabled():
        ref = robot.ik(far)
    assert float(res.pos_err) == pytest.approx(float(ref.pos_err), abs=1e-6)  # the closest in-limit point
    bad = far.clone()
    bad[1, 1] = math.nan
    with pytest.raises(ValueError, match="NaN or infinite"):
        robot.ik(bad)
    with pytest.raises(ValueError, match="NaN or infinite"):
        robot.ik(torch.tensor([0.1, math.inf, 0.0], dtype=torch.float64))
    skew = torch.eye(4, dtype=torch.float64)
    skew[0, 1] = 0.5
    with pytest.raises(ValueError, match="rigid"):
        robot.ik(skew)
    with pytest.raises(ValueError, match="q0"):
        robot.ik(far, q0=torch.full((6,), math.nan, dtype=torch.float64))
    with pytest.raises(TypeError):
        robot.ik(far, not_an_option=1)


def test_ik_dispatch_rules(arms, monkeypatch):
    robot = arms["paper6r"]
    spy = _Spy(monkeypatch)
    with fast.disabled():
        T = robot.fk(robot.random_q(fast.MAX_IK_BATCH + 1, torch.Generator().manual_seed(4)))
    robot.ik(T[:2], method="analytic")
    robot.ik(T[:2], dtype=torch.float32)  # another compute dtype: torch
    dhlearn.load_robot("paper6r", learnable=True).ik(T[:2])
    assert spy.ik == 0
    robot.ik(T[:2], max_seeds=8, max_iter=40, rot_weight=0.5, polish=False)
    assert spy.ik == 1
    from dhlearn.ik.lm import LMOptions

    res = robot.ik(T[:2], options=LMOptions(max_iter=40), pos_tol=1e-7)  # the torch solver's settings object
    assert spy.ik == 2 and bool(res.converged.all()) and float(res.pos_err.max()) <= 1e-7
    with pytest.raises(ValueError, match="max_seeds"):
        robot.ik(T[:2], max_seeds=0)


def test_ros_goal_and_cli_use_the_fast_path(arms, monkeypatch, capsys):
    from dhlearn.ros.goals import IkGoalHandler
    from dhlearn.ros.validate import CartesianGoal

    robot = dhlearn.load_robot("paper6r")
    spy = _Spy(monkeypatch)
    seen = []
    real = fast.try_ik

    def recording(robot_, target, kwargs):
        seen.append(dict(kwargs))
        return real(robot_, target, kwargs)

    monkeypatch.setattr(fast, "try_ik", recording)
    q = torch.tensor([0.2, -0.8, -0.6, 0.5, 0.9, 0.1], dtype=torch.float64)
    T = robot.fk(q).numpy()
    handler = IkGoalHandler(robot)
    handler.set_goal(CartesianGoal(position=T[:3, 3], rotation=T[:3, :3]), q_now=q.numpy() + 0.01)
    assert spy.ik == 1 and "q0" in seen[-1]  # the warm start reaches the solver
    assert np.abs(handler.step(q.numpy()) - q.numpy()).max() < 1e-4

    from dhlearn.cli import main

    rc = main(["ik", "--xyz", "0.3", "0.1", "-0.2", "--rpy", "0", "1.57", "0"])
    assert spy.ik == 2 and rc in (0, 1)
    assert "pos_err" in capsys.readouterr().out
