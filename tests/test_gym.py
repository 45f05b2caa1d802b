"""The gymnasium wrapper on Humanoid-v5 with random actions, alone and in a vector env."""

import mujoco
import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("gymnasium.envs.mujoco")

import jointlimit  # noqa: E402
from jointlimit import SwingCone  # noqa: E402
from jointlimit.gym import JointLimitWrapper, WrapperError, violations  # noqa: E402

CONE = SwingCone(30.0, twist="free")
STEPS = 150


def _make(cone=CONE, **kwargs):
    return JointLimitWrapper(gym.make("Humanoid-v5"), cone, **kwargs)


def test_random_actions_stay_inside_with_corrections_reported():
    env = _make()
    env.action_space.seed(0)
    obs, info = env.reset(seed=0)
    assert info["jointlimit"]["corrections"] == 0
    data = env.unwrapped.data
    total = 0
    for _ in range(STEPS):
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        report = info["jointlimit"]
        total += report["corrections"]
        now = violations(env.limits, data.qpos)
        assert now.max() <= 0.01  # the corrected state is inside
        assert report["violations_deg"].shape == (2,)
        if report["corrections"]:
            assert report["violation_deg"] > 0.0
            for cj in env.limits.composites:
                assert cj.chain.in_range(cj.angles(data.qpos), tol=1e-9)
        # what the agent sees is the corrected state, body forces included (the env
        # computes them after mj_step; a stale cfrc_ext was obs[270:348] of Humanoid)
        mujoco.mj_rnePostConstraint(env.unwrapped.model, data)
        assert np.array_equal(obs, env.unwrapped._get_obs())
        if terminated or truncated:
            env.reset()
    assert total > 0


def test_unwrapped_env_leaves_the_cone():
    env = gym.make("Humanoid-v5")
    env.action_space.seed(0)
    env.reset(seed=0)
    limits = _make().limits  # the same joints on an identical model
    worst = 0.0
    for _ in range(STEPS):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        worst = max(worst, violations(limits, env.unwrapped.data.qpos).max())
        if terminated or truncated:
            env.reset()
    assert worst > 1.0  # so the wrapper's test above can fail


def test_observation_wrappers_below_are_reapplied():
    inner = gym.make("Humanoid-v5")
    doubled = gym.wrappers.TransformObservation(inner, lambda o: 2.0 * o, inner.observation_space)
    env = JointLimitWrapper(doubled, SwingCone(10.0, twist="free"))
    env.reset(seed=1)
    env.action_space.seed(1)
    for _ in range(40):
        obs, _, _, _, info = env.step(env.action_space.sample())
        assert np.allclose(obs, 2.0 * env.unwrapped._get_obs())
    assert env.limits.corrections > 0


def test_vector_env_of_wrapped_envs():
    n = 3
    venv = gym.vector.SyncVectorEnv([lambda: _make() for _ in range(n)])
    venv.action_space.seed(2)
    venv.reset(seed=2)
    seen = 0
    for _ in range(60):
        obs, _, _, _, info = venv.step(venv.action_space.sample())
        assert obs.shape[0] == n
        assert info["jointlimit"]["corrections"].shape == (n,)
        seen += int(info["jointlimit"]["corrections"].sum())
        for sub in venv.envs:
            assert violations(sub.limits, sub.unwrapped.data.qpos).max() <= 0.01
    assert seen > 0
    venv.close()


def test_ball_joint_names_and_mappings_pass_through():
    env = _make(joints=["right_shoulder1+right_shoulder2"])
    assert env.limits.joint_names == ["right_shoulder1+right_shoulder2"]
    env = JointLimitWrapper(
        gym.make("Humanoid-v5"), {("left_shoulder1", "left_shoulder2"): SwingCone(20.0)}
    )
    assert env.limits.joint_names == ["left_shoulder1+left_shoulder2"]


def test_non_mujoco_env_is_refused():
    with pytest.raises(WrapperError, match="not a MuJoCo env") as info:
        JointLimitWrapper(gym.make("CartPole-v1"), CONE)
    assert isinstance(info.value, jointlimit.Error)
    with pytest.raises(WrapperError, match="gymnasium.Env"):
        JointLimitWrapper(object(), CONE)


def test_reported_violation_is_the_angle_the_correction_turned():
    from jointlimit.gym import correction_angles

    env = _make()
    limits, data = env.limits, env.unwrapped.data
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(30):
        before = data.qpos.copy()
        for cj in limits.composites:
            before[cj.qadr] = rng.uniform(cj.chain.lower, cj.chain.upper)
        data.qpos[:] = before
        if not limits.apply(data):
            continue
        turned = correction_angles(limits, before, data.qpos)
        outside = violations(limits, before)
        # at least the violation (the nearest valid orientation is that far), and zero
        # where nothing was outside (beyond the cone's tolerance)
        assert np.all(turned >= outside - 1e-6)
        assert np.all(turned[outside <= CONE.tol_deg] < 1e-4)  # (rounding at the rim)
        assert np.all(turned[outside > 1e-3] > 0.0)
        checked += 1
    assert checked > 5


def test_stateful_observation_wrappers_below_are_refused():
    """NormalizeObservation inside the wrapper counted every corrected step twice in its
    running statistics (57 updates in 31 calls); it is refused there and works outside."""
    inner = gym.wrappers.NormalizeObservation(gym.make("Humanoid-v5"))
    with pytest.raises(WrapperError, match="NormalizeObservation lies between"):
        JointLimitWrapper(inner, CONE)
    env = gym.wrappers.NormalizeObservation(_make())
    env.reset(seed=3)
    env.action_space.seed(3)
    corrected = 0
    for _ in range(30):
        _, _, _, _, info = env.step(env.action_space.sample())
        corrected += info["jointlimit"]["corrections"]
    assert corrected > 0
    assert env.obs_rms.count == pytest.approx(31.0, abs=1e-3)  # a reset and 30 steps


def test_observation_changing_wrappers_that_are_not_observation_wrappers_are_refused():
    """FrameStackObservation (a plain Wrapper) inside the wrapper: a corrected step's
    rebuilt observation lost the stack, outside the observation space. It is refused
    there and works outside."""
    inner = gym.wrappers.FrameStackObservation(gym.make("Humanoid-v5"), 3)
    with pytest.raises(WrapperError, match="FrameStackObservation lies between .* changes"):
        JointLimitWrapper(inner, CONE)
    # the same space, another observation (the maximum of two frames): it was accepted
    # and its observation replaced by the bare one on a corrected step
    inner = gym.wrappers.MaxAndSkipObservation(gym.make("Humanoid-v5"), 2)
    with pytest.raises(WrapperError, match="MaxAndSkipObservation lies between"):
        JointLimitWrapper(inner, CONE)
    env = gym.wrappers.FrameStackObservation(_make(), 3)
    obs, _ = env.reset(seed=3)
    env.action_space.seed(3)
    corrected = 0
    for _ in range(20):
        obs, _, _, _, info = env.step(env.action_space.sample())
        corrected += info["jointlimit"]["corrections"]
        assert env.observation_space.contains(obs)
    assert corrected > 0
    # a wrapper that keeps the space (RecordEpisodeStatistics) is no trouble inside
    JointLimitWrapper(gym.wrappers.RecordEpisodeStatistics(gym.make("Humanoid-v5")), CONE)


def test_measures_refuse_what_is_not_limits():
    with pytest.raises(WrapperError, match="limits must be a jointlimit JointLimits"):
        violations(None, np.zeros(3))
    with pytest.raises(WrapperError, match="limits must be a jointlimit JointLimits"):
        jointlimit.gym.correction_angles("x", np.zeros(3), np.zeros(3))


def test_a_deep_copy_runs_on_its_own_copy_of_the_env():
    import copy
    import pickle

    env = _make()
    twin = copy.deepcopy(env)  # (RL evaluation code copies envs)
    assert isinstance(twin, JointLimitWrapper) and twin.limits is not env.limits
    assert twin.limits.model is twin.unwrapped.model  # the copy's own model
    assert twin.limits.model is not env.unwrapped.model
    env.action_space.seed(1)
    actions = [env.action_space.sample() for _ in range(40)]
    out = []
    for e in (env, twin):
        e.reset(seed=3)
        total = 0
        for a in actions:
            obs, *_, info = e.step(a)
            total += info["jointlimit"]["corrections"]
        out.append((obs, total))
    assert np.array_equal(out[0][0], out[1][0]) and out[0][1] == out[1][1] > 0
    again = pickle.loads(pickle.dumps(env))
    assert again.limits.joint_names == env.limits.joint_names
    limits = pickle.loads(pickle.dumps(env.limits))
    assert limits.joint_names == env.limits.joint_names
    assert limits.corrections == env.limits.corrections


def test_gym_make_of_the_spec_rebuilds_the_wrapped_env():
    """gymnasium records each wrapper in ``env.spec``; ``gym.make(env.spec)`` rebuilds
    the stack from it, which needs the wrapper's arguments recorded."""
    cone = SwingCone(25.0, twist="free")
    joints = ["right_shoulder1+right_shoulder2"]
    env = _make(cone, joints=joints, clip_velocity=False)
    (spec,) = env.spec.additional_wrappers
    assert spec.entry_point == "jointlimit.gym:JointLimitWrapper"
    assert spec.kwargs["limiter"] == cone and spec.kwargs["joints"] == joints
    again = gym.make(env.spec)
    assert isinstance(again, JointLimitWrapper) and again.limits is not env.limits
    assert again.limits.joint_names == env.limits.joint_names
    assert again.limits.model is again.unwrapped.model
    env.action_space.seed(2)
    actions = [env.action_space.sample() for _ in range(30)]
    out = []
    for e in (env, again):
        e.reset(seed=4)
        for a in actions:
            obs, *_, info = e.step(a)
        out.append(obs)
    assert np.array_equal(out[0], out[1])
    default = gym.make(_make().spec)  # the default joints stay the default
    assert default.limits.joint_names == _make().limits.joint_names


def test_correction_angles_of_an_unmoved_joint_are_zero():
    """2 acos of the dot product gave up to 3.8e-6 degrees for a joint whose qpos did
    not change, above the limiters' 1e-6 tolerance."""
    from jointlimit.gym import correction_angles

    env = _make()
    limits = env.limits
    rng = np.random.default_rng(4)
    for _ in range(200):
        q = limits.model.qpos0.copy()
        for adr in limits._qadr:
            r = rng.normal(size=4)
            q[adr : adr + 4] = r / np.linalg.norm(r)
        assert np.max(correction_angles(limits, q, q)) < 1e-12
    env.close()
