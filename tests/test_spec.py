"""Model specs: validation that lists every problem, inheritance, shipped specs by name."""

import re

import pytest

from bayes_rheo.io.spec import (
    DEFAULT_MODEL,
    MODELS,
    SpecError,
    load_spec,
    parse_spec,
)

PARTICLES = ["acrylic-circle", "acrylic-ellipse", "acrylic-pentagon", "vi3", "vi4"]


def test_bad_spec_reports_every_problem():
    text = DEFAULT_MODEL.read_text()
    text = text.replace("median = 0.25", "medain = 0.25").replace(
        'outer = "latent"', 'outer = "open"'
    )
    text = text.replace("cells_per_grain = 8 ", "cells_per_grain = 1 ")
    with pytest.raises(SpecError) as exc:
        parse_spec(text, "bad.toml")
    msg = str(exc.value)
    assert "bad.toml: priors.mu_s.medain: unknown key" in msg
    assert "bad.toml: boundary.outer" in msg
    assert "bad.toml: solver.cells_per_grain" in msg
    with pytest.raises(SpecError, match="not valid TOML"):
        parse_spec("name = ", "broken.toml")


def test_the_free_exponent_needs_its_prior_and_the_cooperative_rheology():
    free = load_spec("free_exponent")
    assert free.exponent == "free" and free.priors.nu.median == 0.5
    assert free.content_hash() != load_spec("cooperative").content_hash()
    base = 'base = "cooperative.toml"\nname = "x"\n'
    cases = {
        'exponent = "free"\n': 'exponent = "free" needs [priors.nu]',
        'rheology = "local"\nexponent = "free"\n[priors.nu]\nmedian = 0.5\nsigma = 0.3\n'
        'why = "w"\n': 'needs rheology = "cooperative"',
        '[hierarchy]\nnu = "pooled"\n': 'they need exponent = "free"',
        'exponent = "free"\n[hierarchy]\nnu = "material"\n[priors.nu]\nmedian = 0.5\n'
        'sigma = 0.3\nwhy = "w"\n': "needs priors.group_scale.nu",
    }
    for text, message in cases.items():
        with pytest.raises(SpecError, match=re.escape(message)):
            parse_spec(base + text, "x.toml")


def test_a_shipped_spec_is_found_by_name(tmp_path, monkeypatch):
    from bayes_rheo.io.spec import shipped_specs

    monkeypatch.chdir(tmp_path)
    assert {"cooperative", "unpooled", "local", "wall_local", "wall_latent"} <= set(
        shipped_specs()
    )
    assert "candidates" not in shipped_specs()
    for name in shipped_specs():
        assert load_spec(name).name == name
    assert load_spec("unpooled") == load_spec(MODELS / "unpooled.toml")
    with pytest.raises(SpecError, match="nosuchspec: cannot read"):
        load_spec("nosuchspec")


def test_specs_start_from_the_default_and_say_what_they_change():
    for name in ("pooled", "shape", "material", "paper", "local", "unpooled"):
        spec = load_spec(MODELS / f"{name}.toml")
        assert spec.name == name
        assert spec.priors == load_spec().priors
    assert load_spec(MODELS / "paper.toml").hierarchy.b == "pooled"
    with pytest.raises(SpecError, match="base: cannot read"):
        parse_spec('base = "nope.toml"\nname = "x"', "x.toml")
    text = (MODELS / "cooperative.toml").read_text()
    start = text.index("[priors.group_scale]")
    stop = text.index("[priors.wall_ratio]")
    with pytest.raises(SpecError, match="needs \\[priors.group_scale\\]"):
        parse_spec(text[:start] + text[stop:], "nogroups.toml")
    with pytest.raises(SpecError, match="hierarchy.A"):
        parse_spec(text.replace('A = "shape+material"', 'A = "shape+colour"'), "typo.toml")
