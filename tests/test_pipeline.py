from dataclasses import dataclass

import pytest

from qwc.errors import PipelineError
from qwc.pipeline import Pass, build_passes, check_requirements, parse_pipeline
from qwc.plugins import registry


def test_parse():
    assert parse_pipeline("a{x=1, y=b},c") == [("a", {"x": "1", "y": "b"}), ("c", {})]
    with pytest.raises(PipelineError, match="given twice"):
        parse_pipeline("a{x=1,x=2}")
    with pytest.raises(PipelineError, match="not key=value"):
        parse_pipeline("a{x}")
    with pytest.raises(PipelineError, match="cannot parse"):
        parse_pipeline("a{x=1")


def test_unknown_pass_and_options():
    reg = registry()
    with pytest.raises(Exception, match="unknown pass 'nope'"):
        build_passes(reg, "nope")
    with pytest.raises(PipelineError, match=r"unknown option\(s\) \['bogus'\]"):
        build_passes(reg, "assign_formats{bogus=1}")
    with pytest.raises(Exception, match="unknown format 'nvfp5'"):
        build_passes(reg, "assign_formats{w=nvfp5}")
    p, = build_passes(reg, "assign_formats{w=fp8_e4m3,a=bf16}")
    assert (p.w, p.a) == ("fp8_e4m3", "bf16")
    assert p.spec() == "assign_formats{w=fp8_e4m3,a=bf16,streams=all}"


@dataclass(frozen=True)
class _Needs(Pass):
    name = "needs"
    requires = ("stats",)


@dataclass(frozen=True)
class _Gives(Pass):
    name = "gives"
    provides = ("stats",)


def test_requirements_checked_before_running():
    check_requirements([_Gives(), _Needs()])
    with pytest.raises(PipelineError, match=r"requires \['stats'\].*provided later by \['gives'\]"):
        check_requirements([_Needs(), _Gives()])
