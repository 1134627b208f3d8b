"""The package's layout, as the README's Design section states it."""

import ast
import glob
import os
import re

import pytest

import jaxcgt

SRC = os.path.join(os.path.dirname(jaxcgt.__file__), "_src")
README = os.path.join(os.path.dirname(__file__), "..", "README.md")


def _readme():
    with open(README) as fh:
        return fh.read()


def _pipeline_order():
    text = _readme()
    para = text[text.index("The import graph reads bottom-up"):]
    para = para[:para.index("no module imports")]
    return re.findall(r"`(\w+)`", para)


def _parse(path):
    with open(path) as fh:
        return ast.parse(fh.read())


def _imports(path):
    tree = _parse(path)
    return {n.module.split(".")[0] for n in ast.walk(tree)
            if isinstance(n, ast.ImportFrom) and n.level == 1 and n.module}


def test_every_module_is_in_the_pipeline_order():
    modules = {os.path.basename(p)[:-3] for p in glob.glob(os.path.join(SRC, "*.py"))} - {
        "__init__"}
    assert set(_pipeline_order()) == modules


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(SRC, "*.py"))))
def test_no_module_imports_one_after_it(path):
    order = _pipeline_order()
    name = os.path.basename(path)[:-3]
    if name == "__init__":
        return
    later = [m for m in _imports(path) if order.index(m) >= order.index(name)]
    assert not later, f"{name} imports {later}, which come after it in the pipeline"


def test_no_private_name_crosses_a_module():
    for path in glob.glob(os.path.join(SRC, "*.py")):
        for n in ast.walk(_parse(path)):
            if isinstance(n, ast.ImportFrom) and n.level >= 1:
                private = [a.name for a in n.names if a.name.startswith("_")]
                assert not private, f"{os.path.basename(path)} imports {private} from {n.module}"


def test_the_design_table_names_every_module():
    text = _readme()
    table = text[text.index("| stage | module | what |"):text.index("The import graph")]
    for path in glob.glob(os.path.join(SRC, "*.py")):
        name = os.path.basename(path)
        if name not in ("__init__.py", "numerics.py"):
            assert f"`{name}`" in table, name
