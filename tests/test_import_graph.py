"""The import layering of DESIGN.md holds in the source: no back-edge, and no cycle even counting
lazy imports."""

from __future__ import annotations

from tools import import_graph as ig


def test_no_import_points_against_the_layers():
    edges = ig.graph()
    assert len(edges) > 100, "the scan found almost no imports: the script is broken"
    assert [f"{e.src} -> {e.dst}" for e in ig.back_edges(edges)] == []


def test_no_import_cycle_counting_lazy_imports():
    assert ig.cycles(ig.graph()) == []


def test_the_scan_sees_a_back_edge_and_a_cycle(tmp_path):
    """The checks can fail: a planted back-edge and a planted cycle are both found."""
    (tmp_path / "companion" / "core").mkdir(parents=True)
    (tmp_path / "radio_drivers").mkdir()
    (tmp_path / "companion" / "__init__.py").write_text("")
    (tmp_path / "companion" / "core" / "__init__.py").write_text("")
    (tmp_path / "companion" / "core" / "a.py").write_text("from companion import b\n")
    (tmp_path / "companion" / "b.py").write_text("import companion.core.a\n")
    (tmp_path / "radio_drivers" / "__init__.py").write_text("")
    (tmp_path / "radio_drivers" / "x.py").write_text("def f():\n    from companion import b\n")
    edges = ig.graph(tmp_path)
    bad = {(e.src, e.dst, e.lazy) for e in ig.back_edges(edges)}
    assert ("companion.core.a", "companion.b", False) in bad  # core reaching outside itself
    assert ("radio_drivers.x", "companion.b", True) in bad  # a lazy import still counts
    assert ig.cycles(edges) == [["companion.b", "companion.core.a"]]


def test_a_circle_closed_by_a_lazy_import_is_found(tmp_path):
    """a -> b at module level, b -> c -> a inside functions: one circle of three."""
    (tmp_path / "companion").mkdir()
    (tmp_path / "companion" / "__init__.py").write_text("")
    (tmp_path / "companion" / "a.py").write_text("from companion import b\n")
    (tmp_path / "companion" / "b.py").write_text("def f():\n    import companion.c\n")
    (tmp_path / "companion" / "c.py").write_text("class C:\n    from companion.a import x\n")
    (tmp_path / "companion" / "d.py").write_text("from companion import a\n")  # on no circle
    edges = ig.graph(tmp_path)
    assert ig.cycles(edges) == [["companion.a", "companion.b", "companion.c"]]
