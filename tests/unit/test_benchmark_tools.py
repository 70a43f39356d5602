"""The benchmark's check for stale bytecode (tools/benchmark.py): where Python may not write
bytecode, an edited module is compiled again by every process of every run."""

from __future__ import annotations

import os
import py_compile

from tools.benchmark import stale_bytecode


def test_edited_or_uncompiled_modules_are_named_and_compiled_ones_are_not(tmp_path):
    package = tmp_path / "lio"
    package.mkdir()
    fresh, edited, never = (package / f"{name}.py" for name in ("fresh", "edited", "never"))
    for source in (fresh, edited, never):
        source.write_text("VALUE = 1\n")
    py_compile.compile(str(fresh), doraise=True)
    py_compile.compile(str(edited), doraise=True)
    assert sorted(stale_bytecode(tmp_path)) == [never]
    edited.write_text("VALUE = 22\n")  # another size
    st = edited.stat()
    os.utime(edited, (st.st_atime, st.st_mtime + 5))
    assert sorted(stale_bytecode(tmp_path)) == [edited, never]
