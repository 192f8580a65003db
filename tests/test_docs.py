"""Documentation that is generated from the code must not drift from it."""

from pathlib import Path

from amrbridge.config import SECTIONS, reference_markdown, reference_rows

ROOT = Path(__file__).resolve().parents[1]


def test_configuration_reference_is_current():
    committed = (ROOT / "docs" / "configuration.md").read_text(encoding="utf-8")
    assert committed == reference_markdown(), (
        "docs/configuration.md is stale: regenerate with "
        "python -c \"from amrbridge.config import reference_markdown; "
        "open('docs/configuration.md','w').write(reference_markdown())\"")


def test_configuration_reference_covers_every_section_and_key():
    text = reference_markdown()
    for name in SECTIONS:
        assert f"\n## {name}\n" in text, name
    assert "see the README" not in text.lower()
    rows = [r for name, section in reference_rows().items() for r in section
            if name in ("drive (generic)", *SECTIONS) or not r.path.startswith(("drive.wheels[i].",
                                                                                "drive.steering_groups[i]."))]
    documented = [line for line in text.splitlines() if line.startswith("| `")]
    for row in rows:  # (a preset's overrides are the generic wheel's keys, documented once)
        lines = [line.replace("\\|", "/") for line in documented if line.startswith(f"| `{row.path}` ")]
        assert any(f"| {row.default.replace('|', '/')} |" in line for line in lines), row.path
        if row.unit and not row.path.startswith("limits."):
            assert any(f"| {row.unit} |" in line for line in lines), row.path
    # units of every physical key, and the axis limits named per axis
    assert "| `limits.angular.z.max_acceleration` | number or null | null | rad/s^2 |" in text
    assert "| `limits.linear.x.max_velocity` | number or null | null | m/s |" in text
    assert "| `control.status_rate` | number | 2.0 | Hz | within [0.1, 100] |" in text


def test_readme_shows_the_two_commands():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "make run" in readme and "make test" in readme


def _python_block(heading: str) -> str:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    section = readme.split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]
    return section.split("```python\n", 1)[1].split("\n```", 1)[0]


def test_as_a_library_snippet_runs_on_the_embedded_default(tmp_path):
    """The README's library snippet, run as written in a fresh interpreter; only the embedded default's
    fixed port 7447 and bus channel are moved (other tests run in parallel on this machine)."""
    import subprocess
    import sys
    import uuid

    from tests.helpers import free_port

    code = _python_block("As a library")
    assert "load_config()" in code and "simulate=True" in code and "RobotClient(cfg)" in code
    port = free_port()
    overrides = [("--set", "zenoh.listen", f"[tcp/127.0.0.1:{port}]"),
                 ("--set", "can.channel", f"doc-{uuid.uuid4().hex[:8]}")]
    moved = code.replace("load_config()", f"load_config(None, {overrides!r})", 1)
    script = tmp_path / "snippet.py"
    script.write_text(moved)
    proc = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True, timeout=90)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 3, proc.stdout
    outcome, accepted = lines[0].split()
    assert outcome == "accepted" and 10 <= int(accepted) <= 40  # 20 Hz × 2 s (coalesced samples count as accepted)
    x, y = (float(part.split("=")[1].split()[0]) for part in lines[1].split("  ")[:2])
    # 0.3 m/s and 0.5 rad/s for 2 s from rest: an arc of radius 0.6 m, θ = 1 rad → (0.6 sin 1, 0.6 (1 − cos 1))
    # = (0.50, 0.28) m; the first pose after the zero is a little short of it (ramps at the acceleration limits)
    assert 0.3 < x < 0.6 and 0.1 < y < 0.35, lines[1]
    assert lines[2] == "running"
