"""Sphinx configuration of the aiflow documentation (``make docs``; the tests build it with warnings as errors)."""

from __future__ import annotations

import importlib
import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# the notebook kernels import this checkout too, whatever is installed
os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
# the notebook kernels show their figures inline (``make`` exports MPLBACKEND=Agg, under which they would not)
os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp_cache"))

project = "aiflow"
author = "The aiflow developers"
copyright = "2026, The aiflow developers"
release = version = "0.1.0"

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "myst_nb",
    "sphinx_copybutton",
]

source_suffix = {".rst": "restructuredtext", ".md": "myst-nb", ".ipynb": "myst-nb"}
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "**.ipynb_checkpoints", "jupyter_execute"]
root_doc = "index"

# MyST: $...$ and $$...$$ maths, ::: fences, heading anchors for [text](page.md#anchor) links
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

# notebooks: executed at build time (never stored with outputs). ``AIFLOW_DOCS_EXECUTE=off`` renders them
# unexecuted (the fast build of the test suite); "force" is what ``make docs`` uses.
nb_execution_mode = os.environ.get("AIFLOW_DOCS_EXECUTE", "force")
nb_execution_timeout = 600
nb_execution_raise_on_error = True
nb_execution_show_tb = True
nb_merge_streams = True

# API reference
autosummary_generate = True
templates_path = ["_templates"]  # a package page: its docstring and its modules; a module page: every member
autosummary_imported_members = False


def _shadowed_modules(packages: tuple[str, ...]) -> list[str]:
    """Modules whose package attribute of the same name is something else (``aiflow.discrete.expected_free_energy``
    is the function of the module it comes from): autosummary would document the function under the module's name,
    so their pages are written here and listed by the package template."""
    import pkgutil

    shadowed = []
    for package_name in packages:
        package = importlib.import_module(package_name)
        for info in pkgutil.walk_packages(package.__path__, package_name + "."):
            parent, _, leaf = info.name.rpartition(".")
            module = importlib.import_module(info.name)
            if getattr(importlib.import_module(parent), leaf, module) is not module:
                shadowed.append(info.name)
    generated = Path(__file__).parent / "api" / "generated"
    generated.mkdir(parents=True, exist_ok=True)
    for name in shadowed:
        title = name.replace("_", r"\_")
        (generated / f"{name}.rst").write_text(f"{title}\n{'=' * len(title)}\n\n.. automodule:: {name}\n")
    return shadowed


autosummary_context = {"shadowed_modules": _shadowed_modules(("aiflow", "physics", "tasks"))}
autodoc_default_options = {"members": True, "undoc-members": True, "show-inheritance": True, "member-order": "bysource"}
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented_params"
autodoc_class_signature = "mixed"
autodoc_preserve_defaults = True
napoleon_numpy_docstring = True
napoleon_google_docstring = False
napoleon_use_rtype = False
# "name : shape description" fields are read as prose, not as cross-referenced types
napoleon_use_param = False
napoleon_use_keyword = False

# every cross-reference must resolve; third-party types are not linked (no intersphinx: the build is offline)
nitpicky = True
nitpick_ignore_regex = [
    (
        r"py:.*",
        r"(torch|tensordict|numpy|np|warp|wp|newton|py_trees|lightning|L|optuna|gpytorch|matplotlib|PIL"
        r"|pytorch_kinematics|cmaes|collections|typing|pathlib|dataclasses|enum|abc|argparse|types)(\..*)?",
    ),
    (r"py:class", r"Tensor|TensorDict|Module|Generator"),  # the same types, named without their package
]

html_theme = "furo"
html_title = "aiflow"
html_static_path: list[str] = []


def _canonical_name(target: str, module: str | None) -> str | None:
    """The defining ``module.qualname`` of the Python object ``target`` names (as seen from ``module``), if any."""
    for name in ([f"{module}.{target}"] if module else []) + [target]:
        parts = name.split(".")
        for split in range(len(parts) - 1, 0, -1):
            try:
                obj = importlib.import_module(".".join(parts[:split]))
            except ImportError:
                continue
            try:
                for attribute in parts[split:]:
                    obj = getattr(obj, attribute)
            except AttributeError:
                break
            owner, qualname = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
            if isinstance(obj, type(importlib)):
                return obj.__name__
            if owner and qualname:
                return f"{owner}.{qualname}"
            return name
    return None


def resolve_short_names(app, env, node, contnode):
    """Resolve a reference the Python domain missed: a re-exported name (``aiflow.mppi.MPPI``, documented where it
    is defined, ``aiflow.mppi.mppi.MPPI``) or a short name (``MPPI`` written in another module) that names exactly
    one documented object. Anything else stays unresolved and fails the ``-W`` build."""
    if node.get("refdomain") != "py":
        return None
    from sphinx.util.nodes import make_refnode

    objects = env.get_domain("py").objects
    target = node["reftarget"].lstrip(".~")
    module, owner = node.get("py:module"), node.get("py:class")
    if node.get("reftype") == "mod":
        for name in ([f"{module}.{target}"] if module else []) + [target]:
            entry = env.get_domain("py").modules.get(name)
            if entry is not None:
                return make_refnode(app.builder, node["refdoc"], entry.docname, entry.node_id, contnode, name)
        return None
    canonical = _canonical_name(target, module)
    if owner and module and canonical is None:
        canonical = _canonical_name(f"{owner}.{target}", module)
    if canonical in objects:
        candidates = [canonical]
    else:
        suffix = [name for name in objects if name.endswith("." + target)]
        near = [name for name in suffix if module and name.startswith(module.rsplit(".", 1)[0] + ".")]
        candidates = near if len(near) == 1 else suffix
    if len(candidates) != 1:
        return None
    entry = objects[candidates[0]]
    return make_refnode(app.builder, node["refdoc"], entry.docname, entry.node_id, contnode, candidates[0])


def drop_torch_docstrings(app, what, name, obj, options, lines):
    """A method without a docstring of its own (``forward``) would show torch's ``nn.Module`` docstring."""
    import torch

    if what == "method" and getattr(obj, "__doc__", "") is None and hasattr(torch.nn.Module, name.rsplit(".", 1)[-1]):
        lines.clear()


def skip_named_tuple_fields(app, what, name, obj, skip, options):
    """A NamedTuple's fields are its signature (and its docstring's Attributes), not members "Alias for field 0"."""
    if (getattr(obj, "__doc__", None) or "").startswith("Alias for field number"):
        return True
    return None


def index_fields_once(app, what, name, obj, options, lines):
    """A dataclass field described in the class docstring's Attributes (napoleon writes an ``attribute``
    directive) is also documented by autodoc as a member: the docstring's copy is not indexed a second time."""
    fields = set(getattr(obj, "__annotations__", {})) if what == "class" else set()
    for index in range(len(lines) - 1, -1, -1):
        match = re.match(r"^(\s*)\.\. attribute:: (\w+)$", lines[index])
        if match and match.group(2) in fields:
            lines.insert(index + 1, f"{match.group(1)}   :no-index:")


_FIELD_SECTIONS = ("Parameters", "Other Parameters", "Attributes", "Keyword Arguments")
_FIELD = re.compile(r"^(\s*)(\*{0,2}[A-Za-z_]\w*(?:(?:, | / )\*{0,2}[A-Za-z_]\w*)*) : (.+)$")
_TYPE = re.compile(r"^[A-Za-z_][\w.]*(\[[^\]]*\])?((\s*\|\s*|\s+or\s+)[A-Za-z_][\w.]*(\[[^\]]*\])?)*(, optional)?$")


def descriptions_after_colons(app, what, name, obj, options, lines):
    """This code base writes numpy fields as ``name : what it is`` (a shape, a sentence) more often than
    ``name : type``: napoleon would print the whole first line as the type, so a field whose text after the colon is
    not a plain type name becomes ``name`` with that text as its description (the docstring itself is unchanged)."""
    section, base, index = None, "", 0
    while index < len(lines):
        line = lines[index]
        following = lines[index + 1].strip() if index + 1 < len(lines) else ""
        if following and set(following) == {"-"}:
            section, base = line.strip(), line[: len(line) - len(line.lstrip())]
        else:
            match = _FIELD.match(line)
            if (
                section in _FIELD_SECTIONS
                and match
                and match.group(1) == base
                and not _TYPE.match(match.group(3).strip())
            ):
                indent = match.group(1)
                lines[index : index + 1] = [f"{indent}{match.group(2)}", f"{indent}    {match.group(3)}"]
                index += 1
        index += 1


def setup(app):
    app.connect("autodoc-process-docstring", descriptions_after_colons, priority=450)
    app.connect("autodoc-process-docstring", index_fields_once, priority=600)
    app.connect("autodoc-skip-member", skip_named_tuple_fields)
    app.connect("missing-reference", resolve_short_names)
    app.connect("autodoc-process-docstring", drop_torch_docstrings, priority=400)
    # the ``#:`` comments of attributes and constants are prose: napoleon would read "u-AIC integral: 0.1 K_i" as
    # "type: description", so it only sees the docstrings of modules, classes and functions
    listeners = app.events.listeners["autodoc-process-docstring"]
    for index, listener in enumerate(listeners):
        if (getattr(listener.handler, "__module__", None) or "").startswith("sphinx.ext.napoleon"):
            napoleon = listener.handler

            def numpy_sections_only(app, what, name, obj, options, lines, napoleon=napoleon):
                if what not in ("attribute", "data", "property"):
                    napoleon(app, what, name, obj, options, lines)

            listeners[index] = listener._replace(handler=numpy_sections_only)
