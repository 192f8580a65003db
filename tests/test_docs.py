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
