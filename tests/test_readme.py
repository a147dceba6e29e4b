"""The README's example runs, and CI finds the README's two set-up commands."""

import pathlib
import re
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_readme_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README, flags=re.S)
    assert blocks, "README.md has no python example"
    for block in blocks:
        exec(compile(block, "README.md", "exec"), {})


def test_ci_runs_exactly_the_readme_commands():
    script = (ROOT / ".ci" / "run").read_text()
    for marker in ("install-command", "test-command"):
        extract = (
            f"sed -n '/<!-- {marker} -->/,/```$/{{/^python/p}}' README.md | head -n 1"
        )
        assert extract in script
        command = subprocess.run(
            ["bash", "-c", extract], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
        assert command.startswith("python "), marker
    assert 'eval "$test_cmd"' in script
