"""What ``rl_roa`` and ``rl_roa.callbacks`` export: names that resolve, and only the SB3 pieces."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import pytest
import rl_roa.callbacks
from stable_baselines3.common.callbacks import BaseCallback

import rl_roa


@pytest.mark.parametrize("package", [rl_roa, rl_roa.callbacks], ids=lambda p: p.__name__)
def test_every_exported_name_resolves(package):
    assert package.__all__ == sorted(set(package.__all__))
    for name in package.__all__:
        assert getattr(package, name) is not None, name


def test_the_callbacks_export_only_sb3_pieces():
    for name in rl_roa.callbacks.__all__:
        obj = getattr(rl_roa.callbacks, name)
        assert issubclass(obj, BaseCallback | gym.Wrapper | Warning), name


def test_import_rl_roa_loads_neither_torch_nor_gymnasium():
    # GPSurrogate, gpmg, System, ... load on first use: `import rl_roa` stays light.
    code = (
        "import sys, rl_roa; "
        "print(sorted(m for m in ('torch', 'gpytorch', 'gymnasium') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
