"""The JSON documents regctl writes and reads back (gains, linearisations)."""

from __future__ import annotations

import pytest

from regctl.design.engine import GainsFileError, load_gains
from regctl.linearization_set import load_linearization
from regctl.linearize import LinearizeError

READERS = [(load_gains, GainsFileError, "gains file", "regctl design"),
           (load_linearization, LinearizeError, "linearisation file", "regctl linearize")]


@pytest.mark.parametrize(("read", "error", "kind", "writer"), READERS)
def test_bad_documents_are_named(tmp_path, read, error, kind, writer):
    with pytest.raises(error, match=f"nope.json: no such {kind}"):
        read(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(error, match=f"bad.json: not valid JSON .*'{writer}'"):
        read(bad)
    other = tmp_path / "other.json"
    other.write_text('{"format": "something-else"}')
    with pytest.raises(error, match=f"other.json: not a regctl {kind} "
                                    r"\(format 'something-else', expected"):
        read(other)
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    with pytest.raises(error, match=f"not a regctl {kind} \\(format None"):
        read(listed)
