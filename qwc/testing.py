"""Test kit for plugin authors, and qwc's pytest plugin (entry point ``pytest11``: loaded by every pytest run in an
environment where qwc is installed; importing it costs nothing until a fixture or check is used).

- ``check_arch_plugin(plugin, config)``: the whole arch-plugin contract (qwc.contract) on a seeded build of
  ``config``; raises ContractError listing every violation, each naming its hook. Usable from any test, like
  scikit-learn's ``check_estimator``.
- ``contract_test(arch, configs)``: the contract check as one test parametrized over configs
  (``test_contract = contract_test("myarch", ["tiny"])`` in a test module).
- fixtures ``golden_plan`` and ``golden_graph``: compare an artifact's plan.json / graphs/<mode>.txt with golden
  files; ``pytest --update-goldens`` rewrites them from the current output instead (review the diff).

See docs/plugins.md ("Testing your plugin") for a complete test file.
"""
from __future__ import annotations

from pathlib import Path

try:
    import pytest
except ImportError:   # check_arch_plugin works without pytest; contract_test and the fixtures need it
    pytest = None


def check_arch_plugin(plugin, config: str | None = None, seed: int = 0):
    """Check the arch plugin ``plugin`` (an ArchPlugin instance, or the name of a registered arch) on a seeded build
    of ``config`` (default: its default config). Returns the ContractReport; raises qwc.contract.ContractError
    (listing every violation) if the contract does not hold."""
    from .contract import ContractError, check_contract
    if isinstance(plugin, str):
        from .plugins import registry
        plugin = registry().arch(plugin)
    config = config or getattr(plugin, "default_config", "tiny")
    model = plugin.build(config, seed=seed)
    report = check_contract(plugin, model)
    if not report.ok:
        raise ContractError(report)
    return report


def contract_test(arch, configs=("tiny",)):
    """A test function (assign it to a ``test_*`` name) that runs ``check_arch_plugin(arch, config)`` for each
    config, one parametrized case each."""
    if pytest is None:
        raise ImportError("qwc.testing.contract_test needs pytest")

    @pytest.mark.parametrize("qwc_config", list(configs))
    def test_arch_contract(qwc_config):
        check_arch_plugin(arch, qwc_config)
    return test_arch_contract


class Goldens:
    """Compares text with golden files; with ``update`` (pytest --update-goldens) writes them instead."""

    def __init__(self, update: bool):
        self.update = update

    def check_text(self, got: str, golden: str | Path) -> None:
        golden = Path(golden)
        if self.update:
            golden.parent.mkdir(parents=True, exist_ok=True)
            golden.write_text(got)
        assert golden.exists(), f"missing golden {golden}; run pytest --update-goldens"
        assert got == golden.read_text(), f"output differs from the golden {golden} (intended? --update-goldens)"

    def plan(self, art, golden_dir) -> None:
        """The artifact's plan.json must equal golden_dir/plan.json."""
        art = _artifact(art)
        self.check_text((art.path / "plan.json").read_text(), Path(golden_dir) / "plan.json")

    def graphs(self, art, golden_dir, modes=None) -> None:
        """Each graphs/<mode>.txt (every mode of the artifact unless ``modes`` names some) must equal
        golden_dir/graphs/<mode>.txt."""
        art = _artifact(art)
        names = sorted(p.stem for p in (art.path / "graphs").glob("*.txt")) if modes is None else list(modes)
        assert names, f"artifact {art.path} has no graphs"
        for m in names:
            self.check_text(art.graph(m), Path(golden_dir) / "graphs" / f"{m}.txt")


def _artifact(art):
    from .artifact import Artifact, read_artifact
    return art if isinstance(art, Artifact) else read_artifact(art)


# --- the pytest plugin proper (pytest11 entry point "qwc.testing") ---------------------------------------------------

def pytest_addoption(parser):
    parser.getgroup("qwc").addoption(
        "--update-goldens", action="store_true", default=False,
        help="qwc golden fixtures: rewrite the golden files from the current output instead of comparing (review "
             "the diff!)")


if pytest is not None:
    @pytest.fixture
    def update_goldens(request) -> bool:
        return bool(request.config.getoption("--update-goldens"))

    @pytest.fixture
    def golden_plan(update_goldens):
        """``golden_plan(artifact_or_dir, golden_dir)``: its plan.json must equal golden_dir/plan.json."""
        return Goldens(update_goldens).plan

    @pytest.fixture
    def golden_graph(update_goldens):
        """``golden_graph(artifact_or_dir, golden_dir, modes=None)``: each graphs/<mode>.txt must equal
        golden_dir/graphs/<mode>.txt."""
        return Goldens(update_goldens).graphs
