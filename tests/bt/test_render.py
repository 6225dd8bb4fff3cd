import py_trees

from aiflow.bt import Action, Condition, count_nodes, node_kinds, render_png, render_text, to_dot


def _tree():
    return py_trees.composites.Sequence(
        "root",
        memory=False,
        children=[
            py_trees.composites.Selector(
                "safety",
                memory=False,
                children=[
                    Condition("battery_ok", lambda: True),
                    Action("charge", lambda: py_trees.common.Status.RUNNING),
                ],
            ),
            Action("work", lambda: py_trees.common.Status.SUCCESS),
        ],
    )


def test_count_nodes_and_kinds():
    tree = _tree()
    assert count_nodes(tree) == 5
    assert node_kinds(tree) == {"control": 2, "condition": 1, "action": 2, "prior": 0}


def test_text_and_dot_name_every_node():
    tree = _tree()
    text, dot = render_text(tree), to_dot(tree)
    for name in ("root", "safety", "battery_ok", "charge", "work"):
        assert name in text and name in dot


def test_png_is_written(tmp_path):
    path = render_png(_tree(), tmp_path / "tree.png", "a tree")
    assert path.stat().st_size > 1000 and path.read_bytes()[:4] == b"\x89PNG"
