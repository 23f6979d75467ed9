"""The run's typed summary: ``to_dict`` is ``passcoord spawn --json``'s object, key for key."""
import json

from passcoord_ros.network.run_summary import BagState, RunSummary, verdict_line

BASE = dict(ids=(1, 2), t=2.0, steps=200, y=(1.5, 1.5), y_star=(1.5, 1.5), max_abs_error=0.0, converged=True,
            mode="lockstep", wall_s=3.0, steps_per_s=100.0)


def test_the_json_object_keeps_spawns_keys_in_order_and_leaves_out_what_does_not_apply():
    s = RunSummary(**BASE)
    assert list(s.to_dict()) == ["ids", "t", "steps", "y", "y_star", "max_abs_error", "converged", "mode", "wall_s",
                                 "steps_per_s", "rejected", "rejected_by_reason", "max_age_steps"]
    assert s.to_dict()["ids"] == [1, 2] and s.to_dict()["y"] == [1.5, 1.5]      # lists, as JSON reads them back
    assert json.loads(json.dumps(s.to_dict())) == s.to_dict()
    assert (s.status, s.exit_code) == ("converged", 0)


def test_the_optional_fields_appear_when_they_apply():
    s = RunSummary(**dict(BASE, converged=False), rejected=2, rejected_by_reason={"auth": 2}, impostors=(3,),
                   components=((1,), (2,)), bag=BagState("/tmp/b", "disk full"), cpu_us_per_agent_step=5.0)
    d = s.to_dict()
    assert d["impostors"] == [3] and d["components"] == [[1], [2]] and "other_runs" not in d
    assert d["bag"] == {"path": "/tmp/b", "complete": False, "error": "disk full"}
    assert list(d)[-3:] == ["impostors", "components", "bag"] and d["cpu_us_per_agent_step"] == 5.0
    assert (s.status, s.exit_code) == ("not converged", 1)
    assert s.verdict(1e-6) == verdict_line(0.0, False, 1e-6) == "max |y_i - y_i*| = 0 (tolerance 1e-06): NOT converged"
    assert BagState("/tmp/b").to_dict() == {"path": "/tmp/b", "complete": True}
