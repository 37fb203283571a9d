import json

import pytest

from qwc.errors import PlanError
from qwc.plan import SCHEMA_VERSION, LayerPlan, QuantPlan, StreamSchedule


def make_plan():
    p = QuantPlan(arch="fastwam", config="tiny", recipe="r", pipeline=["assign_formats"])
    p.layers["a.q"] = LayerPlan(fqn="a.q", stream="action", in_features=64, out_features=128, modes=["action_denoise"],
                                w_format="nvfp4", a_format="nvfp4", a_format_protected="fp8_e4m3")
    p.schedules["action"] = StreamSchedule(stream="action", steps=10, protected_steps=[0], protected_format="fp8_e4m3")
    return p


def test_round_trip():
    p = make_plan()
    q = QuantPlan.from_json(p.to_json())
    assert q == p
    assert q.activation_format("a.q", "action", 0) == "fp8_e4m3"
    assert q.activation_format("a.q", "action", 1) == "nvfp4"


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d.update(bogus=1), "unknown field"),
    (lambda d: d["layers"]["a.q"].update(extra=True), r"layers\['a.q'\]: unknown field"),
    (lambda d: d["layers"]["a.q"].update(in_features="64"), r"in_features: expected int"),
    (lambda d: d["layers"]["a.q"].update(w_format="nvfp3"), "unknown format 'nvfp3'"),
    (lambda d: d["layers"]["a.q"].update(a_format_protected="int2"), "unknown format 'int2'"),
    (lambda d: d.update(schema_version=SCHEMA_VERSION + 1), "newer than this qwc"),
    (lambda d: d.update(schema_version="1"), "schema_version: expected an integer"),
    (lambda d: d["schedules"]["action"].update(protected_steps=[10]), "protected_steps"),
    (lambda d: d["schedules"]["action"].update(protected_steps=[1, 1]), "distinct"),
    (lambda d: d["layers"]["a.q"].update(outlier_channels=64), "outlier_channels"),
    (lambda d: d["layers"]["a.q"].update(group="nope"), "not a group"),
    (lambda d: d["layers"]["a.q"].pop("fqn"), "missing field"),
    (lambda d: d.update(bypass=["a.q"]), "both quantized and bypassed"),
])
def test_schema_violations_are_named(mutate, match):
    d = json.loads(make_plan().to_json())
    mutate(d)
    with pytest.raises(PlanError, match=match):
        QuantPlan.from_json(json.dumps(d))


def test_not_json():
    with pytest.raises(PlanError, match="not valid JSON"):
        QuantPlan.from_json("{nope")
    with pytest.raises(PlanError, match="expected a JSON object"):
        QuantPlan.from_json("[1, 2]")
