"""The README's code snippets run as written, in a fresh interpreter (nothing imported beforehand)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _python_blocks(markdown: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", markdown, flags=re.DOTALL)


def test_the_gymnasium_snippet_runs_as_written():
    blocks = [b for b in _python_blocks((REPO / "README.md").read_text()) if "gymnasium.make" in b]
    assert len(blocks) == 1, "the README should show one gymnasium snippet"
    check = "\nassert obs in env.observation_space and isinstance(reward, float)\nprint('SNIPPET OK')\n"
    done = subprocess.run([sys.executable, "-c", blocks[0] + check], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "SNIPPET OK" in done.stdout


def test_the_module_qualified_id_needs_no_import():
    code = ("import gymnasium\n"
            "env = gymnasium.make('m2i_sim:m2i_sim/Counterfactual-v0', spec='scenarios/unprotected_left.toml',"
            " reactor_policy='oracle')\n"
            "obs, info = env.reset(seed=0)\nprint(obs.shape)\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "(3, 7)"
