"""Importing dvac or dvac.integrations never imports a framework; names resolve lazily."""

from __future__ import annotations

import subprocess
import sys

import pytest

FRAMEWORKS = ("torch", "jax", "diffusers", "lerobot")


def run(code: str) -> None:
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_importing_the_package_imports_no_framework():
    run(
        "import sys, dvac, dvac.integrations as I; dir(I); "
        "I.DVACActionChunkBroker; I.dvac_server_outputs; I.ConventionWarning; "
        f"bad = [m for m in {FRAMEWORKS!r} if m in sys.modules]; assert not bad, bad"
    )


def test_adapter_modules_import_their_framework_only_when_used():
    run(
        "import sys, dvac.integrations as I; "
        "I.TorchFlowPolicy; I.LeRobotFlowCapture; I.Gr00tFlowCapture; I.SchedulerCapture; I.jax_sample_with_estimates; "
        f"bad = [m for m in {FRAMEWORKS!r} if m in sys.modules]; assert not bad, bad"
    )


def test_unknown_names_raise_attribute_error():
    import dvac.integrations as integrations

    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        integrations.Nope  # noqa: B018
    assert "DVACLeRobotPolicy" in dir(integrations)
