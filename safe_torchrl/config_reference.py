"""docs/CONFIG.md, generated from safe_torchrl/config.py: every key, its default, its rule and its meaning.

    python -m safe_torchrl.config_reference > docs/CONFIG.md

The meaning is the comment on (or just above) the key's line in the schema; the rule is what
:func:`safe_torchrl.config.validate` checks for that key (read from its ``_check`` calls) or
the choices of an enum-typed key. A test regenerates the file and compares, so the reference
cannot drift from the code.
"""
from __future__ import annotations

import ast
import dataclasses
import inspect
import sys
from enum import Enum

from safe_torchrl import config

GROUPS = [("", config.ConfigSchema, "the run"), ("env.", config.EnvConfig, "the environment (VMAS navigation)"),
          ("safety.", config.SafetyConfig, "the safety layer"),
          ("safety.model.", config.ConstraintModelConfig, "the constraint model: its data set and fit"),
          ("safety.neighbours.", config.NeighboursConfig, "which pairs get rows")]


def algorithm_groups() -> list[tuple[str, type, str, object]]:
    """One ``algo.`` section per registered algorithm: (prefix, config class, title, the modules
    that hold its rules: its ``check_config``'s and the shared checks of ``algorithms.common``)."""
    from safe_torchrl.algorithms import ALGORITHMS, algorithm_module, common, config_class

    groups = []
    for name, entry in ALGORITHMS.items():
        check = getattr(algorithm_module(name), "check_config", None)
        modules = [inspect.getmodule(check), common] if check else []
        groups.append(("algo.", config_class(name), f"`algo={name}`, the {entry.display_name} learner", modules))
    return groups


def field_comments(cls) -> dict[str, str]:
    """The comment on each field's line, or the comment lines right above it (a subclass's own
    comment over its base's)."""
    comments: dict[str, str] = {}
    for base in reversed(cls.__mro__):
        if dataclasses.is_dataclass(base) and base is not object:
            comments.update({k: v for k, v in _own_field_comments(base).items() if v or k not in comments})
    return comments


def _own_field_comments(cls) -> dict[str, str]:
    lines, _ = inspect.getsourcelines(cls)
    comments, above = {}, []
    for line in lines:
        stripped = line.strip()
        if stripped.startswith("#"):
            above.append(stripped.lstrip("# ").rstrip())
            continue
        name = stripped.split(":", 1)[0]
        if ":" in stripped and name.isidentifier() and not stripped.startswith(("class", "def", '"""')):
            inline = stripped.split("#", 1)[1].strip() if "#" in stripped else ""
            comments[name] = " ".join(part for part in (" ".join(above), inline) if part)
        above = []
    return comments


def _field(expression: ast.AST) -> str:
    """An f-string field of a rule: its value where it needs no run (the registry's names), else
    ``<expression>`` (the value the message names when it is raised)."""
    from safe_torchrl.algorithms import ALGORITHMS

    text = ast.unparse(expression)
    if text == "sorted(ALGORITHMS)":
        return str(sorted(ALGORITHMS))
    return f"<{text}>"


def _literal(node: ast.AST) -> str:
    """A rule message's text: string constants as they are, f-string fields by :func:`_field`."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr):
        return "".join(v.value if isinstance(v, ast.Constant) else _field(v.value) for v in node.values)
    if isinstance(node, ast.BinOp):
        return _literal(node.left) + _literal(node.right)
    return ast.unparse(node)


CHECK_NAMES = ("_check", "check", "check_value")  # the names config checks call check_value by


def validation_rules(module=config) -> dict[str, list[str]]:
    """Per key, the rules of the ``check_value(ok, key, value, rule)`` calls in ``module``."""
    rules: dict[str, list[str]] = {}
    for node in ast.walk(ast.parse(inspect.getsource(module))):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) in CHECK_NAMES and len(node.args) == 4:
            key = _literal(node.args[1])
            rule = _literal(node.args[3])
            if rule not in rules.setdefault(key, []):
                rules[key].append(rule)
    return rules


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
    else:
        return "(required)"
    if dataclasses.is_dataclass(value):
        return None
    if isinstance(value, Enum):
        value = value.value
    if isinstance(value, list):
        value = [v.value if isinstance(v, Enum) else v for v in value]
    return "null" if value is None else repr(value).replace("'", "")


def _type(f: dataclasses.Field) -> str:
    kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    enum = getattr(config, kind.removeprefix("Optional[").removesuffix("]"), None)
    if isinstance(enum, type) and issubclass(enum, Enum):
        return " \\| ".join(m.value for m in enum)
    if kind.startswith("List["):  # a list of an enum's members
        member = getattr(config, kind.removeprefix("List[").removesuffix("]"), None)
        if isinstance(member, type) and issubclass(member, Enum):
            return "list of " + " \\| ".join(m.value for m in member)
    if kind.startswith("Dict["):
        return "dict"
    return kind.replace("Optional[", "").replace("]", "") + (" or null" if "Optional" in kind else "")


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def reference() -> str:
    rules = validation_rules()
    out = ["# Configuration reference", "",
           "Every key of `python train.py key=value`, generated from `safe_torchrl/config.py` by "
           "`python -m safe_torchrl.config_reference` (a test keeps this file in sync). *Rule* is what is "
           "checked at start-up, before anything runs; the presets (`safety=`, `experiment=`, `algo=`) set some "
           "keys to other values than the defaults shown here: `python train.py [overrides] --cfg job` prints "
           "the composed config.", ""]
    sections = [(prefix, cls, title, rules) for prefix, cls, title in GROUPS]
    for prefix, cls, title, modules in algorithm_groups():
        own: dict[str, list[str]] = {}
        for module in modules:
            for key, found in validation_rules(module).items():
                own.setdefault(key, []).extend(r for r in found if r not in own.get(key, []))
        sections.append((prefix, cls, title, {k: rules.get(k, []) + [r for r in own.get(k, []) if r not in
                                                                     rules.get(k, [])] for k in set(rules) | set(own)}))
    for prefix, cls, title, rules in sections:
        doc = " ".join((inspect.getdoc(cls) or "").split("\n\n")[0].split())
        out += [f"## `{prefix.rstrip('.') or 'top level'}`: {title}", "", doc,
                "", "| key | type | default | rule | meaning |", "|---|---|---|---|---|"]
        comments = field_comments(cls)
        for f in dataclasses.fields(cls):
            default = _default(f)
            if default is None:
                continue  # a nested group: its own section
            key = prefix + f.name
            rule = "; ".join(rules.get(key, []))
            out.append(f"| `{key}` | {_type(f)} | `{default}` | {_cell(rule)} | {_cell(comments.get(f.name, ''))} |")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


if __name__ == "__main__":
    sys.stdout.write(reference())
