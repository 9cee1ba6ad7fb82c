"""SemanticBC-DecAF's followers fly DecAF while the broadcast has gone quiet (session 7).

Below the digital baseline's cliff no image ever decodes; the informed networks with an empty
map and a planner on local discs did worse than DecAF there (27 vs 46 % on the wall, N = 8).
The shipped SemanticBC-DecAF manifest names DecAF as its fallback: policy-eval and the flying
agent switch a follower to it after 3 s without an image, by one rule."""

from pathlib import Path
from types import SimpleNamespace

import pytest

from autonomy.flight.control import ControlStep
from autonomy.policy.evaluate import evaluate
from autonomy.policy.map_source import FALLBACK_S
from autonomy.policy.model import FormationPolicy

MODELS = Path(__file__).resolve().parents[1] / "models"


@pytest.fixture(scope="module")
def pair():
    pol = FormationPolicy.load(MODELS / "policy_semanticbc.pt")
    fb = pol.fallback()
    assert fb is not None and fb.path.name == "policy_decaf.pt"
    return pol, fb


def test_fallback_never_flies_while_images_arrive(pair):
    pol, fb = pair
    cond = {"perception_scheme": "codec_ppo", "channel": "awgn", "snr_db": -5.0}  # the codec never loses an image
    with_fb = evaluate(pol, scenario="wall", n_uavs=4, episodes=8, seed=515153, condition=cond, fallback=fb)
    without = evaluate(pol, scenario="wall", n_uavs=4, episodes=8, seed=515153, condition=cond)
    assert with_fb["_fallback_steps"] == 0
    assert (with_fb["success_rate"], with_fb["time_to_target_s"]) == (without["success_rate"], without["time_to_target_s"])


@pytest.mark.slow
def test_below_the_digital_cliff_the_followers_fly_as_well_as_decaf(pair):
    pol, fb = pair
    cond = {"perception_scheme": "digital", "channel": "awgn", "snr_db": -5.0}  # every image lost
    kw = dict(scenario="wall", n_uavs=8, episodes=48, seed=515152)
    with_fb = evaluate(pol, condition=cond, fallback=fb, **kw)
    without = evaluate(pol, condition=cond, **kw)
    decaf = evaluate(fb, **kw)
    assert with_fb["_fallback_steps"] > 0
    assert with_fb["success_rate"] >= without["success_rate"] + 0.1, (with_fb["success_rate"], without["success_rate"])
    assert abs(with_fb["success_rate"] - decaf["success_rate"]) <= 0.1, (with_fb["success_rate"], decaf["success_rate"])


def test_flying_agent_switches_by_the_same_rule():
    pol, fb = object(), object()
    stats = SimpleNamespace(fallback_policy_steps=0)
    a = SimpleNamespace(policy=pol, planner=True, fallback_policy=fb, fallback_planner=False, _policy_t0=None,
                        last_payload_s=None, cfg=SimpleNamespace(payload_fallback_s=FALLBACK_S), stats=stats)
    step = ControlStep.flying_policy
    assert step(a, 10.0) == (pol, True)                   # the policy's start counts as a payload
    assert step(a, 10.0 + FALLBACK_S) == (pol, True)
    assert step(a, 10.1 + FALLBACK_S) == (fb, False)      # quiet too long: DecAF, without the planner
    a.last_payload_s = 14.0
    assert step(a, 15.0) == (pol, True)                   # a decoded payload brings the policy back
    assert step(a, 17.5) == (fb, False)
    assert stats.fallback_policy_steps == 2
    a.fallback_policy = None                              # no fallback named (or --no-fallback-policy)
    assert step(a, 30.0) == (pol, True)
