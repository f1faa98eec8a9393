"""Property-based checks (hypothesis) of the loaders' parsers: random and malformed files get a
:class:`~navintent_torch.data.DataError` (a ``ValueError`` naming the file and line) or load,
never any other exception."""

from __future__ import annotations

import math

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from navintent_torch.data import DataError, load_eth_ucy, load_sfu_store_nav  # noqa: E402
from navintent_torch.data.eth_ucy import read_eth_ucy_file  # noqa: E402
from navintent_torch.data.sfu_store_nav import read_sfu_file  # noqa: E402
from navintent_torch.data.tracks import read_numeric_table  # noqa: E402

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64), st.integers(-(10**6), 10**6), st.floats(-50, 50)
)
field = st.one_of(numbers.map(repr), st.sampled_from(["", " ", "x", "nan", "1e999", "--1", "0x10", "1,2", "\t"]))
line = st.lists(field, min_size=0, max_size=6)
sep = st.sampled_from([",", "\t", " ", ";"])


@st.composite
def text_files(draw):
    """Mostly table-like text: rows of numbers and junk with a separator, blank lines, odd bytes."""
    s = draw(sep)
    rows = draw(st.lists(line, min_size=0, max_size=30))
    text = "\n".join(s.join(r) for r in rows)
    if draw(st.booleans()):
        text = draw(st.text(max_size=200)) + text
    return text.encode("utf-8", errors="surrogatepass") if draw(st.booleans()) else draw(st.binary(max_size=300))


@st.composite
def numeric_tables(draw, ncols):
    """Well-formed numeric tables of ``ncols`` columns with arbitrary (also repeated, decreasing,
    huge) values: what a parser must handle without crashing."""
    n = draw(st.integers(0, 40))
    vals = draw(
        st.lists(
            st.lists(st.floats(-1e7, 1e7, allow_nan=False, width=64), min_size=ncols, max_size=ncols),
            min_size=n,
            max_size=n,
        )
    )
    return vals


def _write(tmp_path, name, data: bytes):
    p = tmp_path / name
    try:
        p.write_bytes(data.encode("utf-8", errors="surrogatepass") if isinstance(data, str) else data)
    except UnicodeEncodeError:
        p.write_bytes(b"\xff\xfe")
    return p


@SETTINGS
@given(data=text_files())
def test_random_files_give_data_errors(tmp_path, data):
    p = _write(tmp_path, "f_translation.csv", data)
    for read in (
        lambda: read_numeric_table(p, (3, 4), ",", "t, x, y, z"),
        lambda: read_sfu_file(p),
        lambda: read_eth_ucy_file(p),
    ):
        try:
            read()
        except DataError:
            pass


@SETTINGS
@given(rows=numeric_tables(4), step=st.sampled_from([None, "sorted", "frames"]))
def test_numeric_tables_load_or_give_data_errors(tmp_path, rows, step):
    """Any table of numbers: the SFU and ETH/UCY loaders load it or raise DataError (duplicate
    frames, time going back, too few samples, no segment long enough...), nothing else."""
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
    if step == "sorted" and len(a):
        a[:, 0] = np.sort(a[:, 0]) % 1e5
    elif step == "frames" and len(a):
        a[:, 0] = np.round(np.abs(a[:, 0]) % 400) * 10
        a[:, 1] = np.round(np.abs(a[:, 1]) % 4)
    sfu = tmp_path / "r_translation.csv"
    sfu.write_text("\n".join(",".join(repr(float(v)) for v in r) for r in a))
    eth = tmp_path / "r.txt"
    eth.write_text("\n".join("\t".join(repr(float(v)) for v in r) for r in a))
    for load, p in ((load_sfu_store_nav, sfu), (load_eth_ucy, eth)):
        try:
            res = load(p)
        except DataError:
            continue
        for t in res.tracks:  # what loads is finite and within the model's bounds (Track checks it)
            assert t.states.isfinite().all() and math.isfinite(t.h)
            assert t.meta["ghosts_gated"] >= 0
