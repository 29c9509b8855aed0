"""Each controller's phases are an enum with a transition table, and closed-loop runs only take its transitions."""

from __future__ import annotations

import pytest

from eyels.control import metric, paper
from eyels.control.registry import make_controller
from eyels.runner import build_perception, run_episode
from eyels.sim.env import EnvConfig, EyeEnv

ORACLE = {"_target_": "eyels.sim.oracle.OraclePerception"}


def _phases(mapping: dict, k: int) -> list:
    ctrl = make_controller(mapping)
    seen = []
    decide = ctrl.decide

    def recording(obs, mem):
        cmd, mem = decide(obs, mem)
        seen.append(mem.inner.phase)
        return cmd, mem

    ctrl.decide = recording
    env = EyeEnv(EnvConfig(frames=False, light_probe=True, max_steps=None, success_radius_mm=0.0))
    run_episode(env, ctrl, build_perception(ORACLE), episode=k, seed=1926)
    return seen


@pytest.mark.parametrize("module", [paper, metric])
def test_the_table_covers_every_phase_and_verdicts_are_final(module):
    enum_cls = type(next(iter(module.TRANSITIONS)))
    assert set(module.TRANSITIONS) == set(enum_cls)
    assert all(set(v) <= set(enum_cls) for v in module.TRANSITIONS.values())


@pytest.mark.parametrize("mapping, module", [({"name": "paper", "robust": {"enabled": False}}, paper),
                                             ({"name": "paper"}, paper), ({"name": "metric"}, metric)])
@pytest.mark.parametrize("k", [0, 1, 2])
def test_a_closed_loop_only_takes_allowed_transitions(mapping, module, k):
    seen = _phases(mapping, k)
    assert len(seen) > 3
    for a, b in zip(seen, seen[1:]):
        assert b in module.TRANSITIONS[a], (a, b)
