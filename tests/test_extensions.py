"""torchsph.extensions: the build folder of an extension is keyed by what the build depends on.

Two checkouts with different sources get two folders (they never rebuild each other's
extensions); identical sources, wherever they lie, share one. Nothing is compiled here: the
folder comes from the key function alone.
"""
from __future__ import annotations

import dataclasses

import pytest

from torchsph import extensions
from torchsph.extensions import INTERACTIONS, NEIGHBORS, Extension, build_directory, build_key


def _checkout(root, kernel_body: str, header_body: str = "inline int two() { return 2; }\n") -> Extension:
    """A small op in folder ``root``: schema, CPU and CUDA files and a header the CPU file includes."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "op.cpp").write_text("// schema\n#include \"common.h\"\n")
    (root / "common.h").write_text("#pragma once\n#include \"deep.h\"\n")
    (root / "deep.h").write_text(header_body)
    (root / "op_cpu.cpp").write_text(f"#include \"common.h\"\n{kernel_body}\n")
    (root / "op_cuda.cu").write_text("#include \"common.h\"\n")
    return Extension("torchsph_test_op", "op.cpp", "op_cpu.cpp", "op_cuda.cu", folder=root)


@pytest.fixture(autouse=True)
def _build_root(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHSPH_BUILD_DIR", str(tmp_path / "cache"))


def test_different_sources_give_different_folders(tmp_path):
    a = _checkout(tmp_path / "a", "int f() { return 1; }")
    b = _checkout(tmp_path / "b", "int f() { return 2; }")
    assert build_key(a, False) != build_key(b, False)
    da, db = build_directory(a, False), build_directory(b, False)
    assert da != db and da.parent == db.parent == tmp_path / "cache"
    assert da.name.startswith("torchsph_test_op_cpu-") and da.is_dir()


def test_same_sources_share_a_folder_wherever_they_lie(tmp_path):
    a = _checkout(tmp_path / "a", "int f() { return 1; }")
    b = _checkout(tmp_path / "elsewhere" / "b", "int f() { return 1; }")
    assert build_directory(a, False) == build_directory(b, False)
    assert build_key(a, False) == build_key(a, False)


def test_a_header_included_two_levels_down_is_part_of_the_key(tmp_path):
    a = _checkout(tmp_path / "a", "int f() { return 1; }")
    b = _checkout(tmp_path / "b", "int f() { return 1; }", header_body="inline int two() { return 3; }\n")
    assert a.files(False) == ["common.h", "deep.h", "op.cpp", "op_cpu.cpp"]
    assert build_key(a, False) != build_key(b, False)


def test_flags_and_device_build_are_part_of_the_key(tmp_path):
    a = _checkout(tmp_path / "a", "int f() { return 1; }")
    assert build_key(a, False) != build_key(dataclasses.replace(a, cflags=("-O2",)), False)
    assert build_key(a, False) != build_key(dataclasses.replace(a, cpu_only_cflags=("-fopenmp",)), False)
    assert build_key(a, False) != build_key(a, True)  # the CUDA file and flags, the CUDA version
    assert a.files(True) == ["common.h", "deep.h", "op.cpp", "op_cpu.cpp", "op_cuda.cu"]


def test_torch_version_is_part_of_the_key(tmp_path, monkeypatch):
    a = _checkout(tmp_path / "a", "int f() { return 1; }")
    before = build_key(a, False)
    monkeypatch.setattr(extensions.torch, "__version__", "0.0.0-other")
    assert build_key(a, False) != before


def test_a_missing_include_is_a_clear_error(tmp_path):
    a = _checkout(tmp_path / "a", "#include \"nowhere.h\"\nint f() { return 1; }")
    with pytest.raises(FileNotFoundError, match="nowhere.h"):
        build_key(a, False)


def test_the_project_extensions_hash_their_shared_headers():
    """The real ops: every build hashes its schema, its device files and the headers they include."""
    assert NEIGHBORS.files(False) == ["common.h", "neighbors.cpp", "neighbors.h", "neighbors_args.h",
                                      "neighbors_cpu.cpp"]
    assert INTERACTIONS.files(True) == ["common.h", "interactions.cpp", "interactions.h", "interactions_args.h",
                                        "interactions_cpu.cpp", "interactions_cuda.cu"]
    assert build_key(NEIGHBORS, False) != build_key(INTERACTIONS, False)
