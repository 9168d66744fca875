"""Every entry point loads, cheaply: one broken plugin breaks every ns-* command for the user."""

import subprocess
import sys
import tomllib
from importlib.metadata import entry_points
from pathlib import Path

import pytest

PYPROJECT = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
DECLARED = PYPROJECT["project"]["entry-points"].get("nerfstudio.method_configs", {})


def test_installed_entry_points_match_pyproject():
    installed = {
        ep.name: ep.value for ep in entry_points(group="nerfstudio.method_configs") if ep.value.startswith("vqff_ns")
    }
    assert installed == DECLARED, "reinstall the package (pip install -e .) after changing entry points"
    scripts = {ep.name: ep.value for ep in entry_points(group="console_scripts") if ep.value.startswith("vqff_ns")}
    assert scripts == PYPROJECT["project"]["scripts"]


@pytest.mark.parametrize("name", sorted(DECLARED) or ["<none>"])
def test_method_entry_point_loads(name):
    if name == "<none>":
        pytest.skip("no methods declared yet")
    from nerfstudio.plugins.types import MethodSpecification

    ep = next(ep for ep in entry_points(group="nerfstudio.method_configs") if ep.name == name)
    spec = ep.load()
    assert isinstance(spec, MethodSpecification)
    assert spec.config.method_name == name
    assert spec.description


def test_package_import_is_cheap():
    code = (
        "import sys, vqff_ns, vqff_ns.scripts.vqff\n"
        + "".join(
            f"import {ep.value.split(':')[0]}\n"
            for ep in entry_points(group="nerfstudio.method_configs")
            if ep.value.startswith("vqff_ns")
        )
        + "heavy = [m for m in ('open_clip', 'timm', 'gsplat.cuda._backend', 'diffusers', 'faiss', 'fast_slic') if m in sys.modules]\n"
        + "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


def test_nerfstudio_plugin_discovery_still_works():
    """Importing nerfstudio's method registry runs every plugin; ours must not raise (or break the others)."""
    code = "from nerfstudio.configs.method_configs import all_methods; print(' '.join(all_methods))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    methods = out.stdout.strip().splitlines()[-1].split()
    assert "nerfacto" in methods and "splatfacto" in methods
    assert set(DECLARED) <= set(methods)
