"""``slam.protocol``'s parsing of ``--predictor-option KEY=VALUE``: values typed where they
read as numbers or booleans, names checked."""

from __future__ import annotations

import pytest

from slam.errors import SlamError


@pytest.mark.parametrize("text, expected", [
    ("seed=1", ("seed", 1)), ("min_depth=0.3", ("min_depth", 0.3)),
    ("bf16=true", ("bf16", True)), ("bf16=False", ("bf16", False)),
    ("checkpoint_dir=a/b=c", ("checkpoint_dir", "a/b=c")), ("x=nan", ("x", "nan")),
    ("x=" + "9" * 30, ("x", "9" * 30)), ("x=", ("x", "")),
])
def test_predictor_options_are_typed_where_they_read_as_numbers_or_bools(text, expected):
    from slam.protocol import parse_option

    assert parse_option(text) == expected
    assert type(parse_option(text)[1]) is type(expected[1])


@pytest.mark.parametrize("text", ["seed", "=1", " =1", "no such=1", "1x=2"])
def test_a_predictor_option_without_a_name_is_refused(text):
    from slam.protocol import parse_option

    with pytest.raises(SlamError, match="--predictor-option"):
        parse_option(text)
