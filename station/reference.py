"""The scenario reference: every section and key with its type, default, unit and valid range.

    python -m station.reference [--out docs/scenario.md]

Everything comes from the code, so the reference cannot drift from it: the keys,
types and defaults from the :class:`~station.scenario.Scenario` dataclass and the
section dataclasses it holds (walked on a default ``Scenario()``), the
descriptions from their field comments and ``Attributes:`` docstrings, the units
from those descriptions (``(m)``, ``# kg``) or the key's suffix (``_m``, ``_s``,
``_deg``), and the valid ranges from the checks that
:func:`station.scenario.validate_scenario` runs (``positive``, ``one_of``,
``ConfigProblem`` messages ...) and from ``Valid:`` notes in the docstrings.
Drake's own config structs are listed with their keys and defaults; their
meaning is in Drake's documentation.
"""

import argparse
import ast
import dataclasses
import importlib
import inspect
import io
import re
import sys
import textwrap
import tokenize
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.common.schema import Transform

from station.errors import cli_entry

DRAKE_DOCS = "https://drake.mit.edu/pydrake/index.html"

# Units a description may name in parentheses, or start with (``# rad/s, every joint``).
_UNITS = ("m", "s", "kg", "kPa", "N", "deg", "rad", "rad/s", "rad/s^2", "m/s", "1/m", "px",
          "Hz", "N·m/rad", "N·m·s/rad")
# Units implied by a key's suffix when its description names none.
_SUFFIX_UNITS = (("_per_second", "1/s"), ("_kpa", "kPa"), ("_deg", "deg"), ("_m", "m"),
                 ("_s", "s"), ("_px", "px"), ("_N", "N"))

# station.checks helpers: the valid range each one enforces.
_CHECK_RANGES = {"positive": "> 0", "non_negative": ">= 0", "at_least_one": ">= 1",
                 "fraction": "0..1", "rgba": "3 or 4 colour components in 0..1"}


@dataclass
class Key:
    """One row of the reference."""

    key: str  # dotted, from the top of the scenario file
    type: str
    default: str
    unit: str = ""
    valid: list[str] = field(default_factory=list)
    description: str = ""


@dataclass
class Section:
    """A top-level section of the scenario file (or the top-level keys themselves)."""

    name: str
    title: str
    keys: list[Key]
    drake: str = ""  # the Drake struct's name, for Drake's own config sections


# ---------------------------------------------------------------------------
# Keys, types and defaults from the dataclasses.


def collect_sections() -> list[Section]:
    """The reference of the current code, section by section, in the Scenario's order."""
    from station.scenario import Scenario  # Imported here: the CLI parses args first.

    scenario = Scenario()
    hints = typing.get_type_hints(Scenario)
    top = Section("", "Top-level keys", [])
    sections = [top]
    for f in dataclasses.fields(Scenario):
        value = getattr(scenario, f.name)
        notes = _field_notes(Scenario)
        if dataclasses.is_dataclass(value):
            cls = type(value)
            section = Section(f.name, _first_line(cls.__doc__), [])
            section.keys = _dataclass_keys(value, prefix=f.name)
            sections.append(section)
        elif _is_drake_struct(value):
            title = notes.get(f.name, "") or f"Drake's `{type(value).__name__}`"
            section = Section(f.name, title, _drake_keys(value, prefix=f.name),
                              drake=type(value).__name__)
            sections.append(section)
        else:
            top.keys.append(_leaf_key(f.name, hints[f.name], value, notes.get(f.name, "")))
    _add_valid_ranges(sections)
    return sections


def _dataclass_keys(obj: typing.Any, *, prefix: str) -> list[Key]:
    cls = type(obj)
    hints = typing.get_type_hints(cls)
    notes, units = _field_comments(cls)
    keys = []
    for f in dataclasses.fields(cls):
        if f.name.startswith("_"):
            continue
        value = getattr(obj, f.name)
        key = f"{prefix}.{f.name}"
        item = _list_item_dataclass(hints[f.name])
        if dataclasses.is_dataclass(value):
            keys += _dataclass_keys(value, prefix=key)
        elif _is_drake_struct(value):
            keys += _drake_keys(value, prefix=key)
        else:
            keys.append(_leaf_key(key, hints[f.name], value, notes.get(f.name, ""),
                                  units.get(f.name, "")))
            if item is not None:  # A list of sections: the keys of each item.
                keys += _dataclass_keys(item(), prefix=f"{key}[]")
    return keys


def _list_item_dataclass(annotation: typing.Any) -> type | None:
    if typing.get_origin(annotation) is list:
        (item,) = typing.get_args(annotation) or (None,)
        if dataclasses.is_dataclass(item):
            return item
    return None


def _drake_keys(obj: typing.Any, *, prefix: str) -> list[Key]:
    name = type(obj).__name__
    return [Key(f"{prefix}.{f.name}", _type_name(f.type), _default_text(getattr(obj, f.name)),
                description=f"Drake `{name}.{f.name}`")
            for f in type(obj).__fields__]


def _leaf_key(key: str, annotation: typing.Any, value: typing.Any, note: str,
              unit: str = "") -> Key:
    description, valid = _split_valid(note)
    unit = unit or _unit(key.rsplit(".", 1)[-1], description)
    if description == unit:
        description = ""
    return Key(key, _type_name(annotation), _default_text(value), unit=unit,
               valid=[valid] if valid else [], description=description)


def _is_drake_struct(value: typing.Any) -> bool:
    return hasattr(type(value), "__fields__") and not isinstance(value, Transform)


def _type_name(annotation: typing.Any) -> str:
    if annotation is Transform:
        return "pose"
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(annotation)
        names = [_type_name(a) for a in args if a is not type(None)]
        text = " or ".join(names)
        return f"{text} or null" if type(None) in args else text
    if origin is not None:
        args = ", ".join(_type_name(a) for a in typing.get_args(annotation))
        return f"{origin.__name__}[{args}]"
    name = getattr(annotation, "__name__", str(annotation))
    return re.sub(r"𝓣.*", "", name)  # Drake's templated names: DeterministicVector𝓣3𝓤


def _default_text(value: typing.Any) -> str:
    if isinstance(value, Transform):
        text = f"translation {_default_text(value.translation)}"
        rotation = value.rotation.value
        if hasattr(rotation, "deg"):
            text += f", rotation !Rpy deg {_default_text(rotation.deg)}"
        if value.base_frame:
            text += f", base_frame {value.base_frame}"
        return text
    if isinstance(value, np.ndarray):
        return _default_text(value.tolist())
    if isinstance(value, float):
        return f"{value:g}" if abs(value) >= 1e-4 or value == 0 else repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_default_text(v) for v in value) + "]"
    if isinstance(value, str):
        return f'"{value}"'
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    return re.sub(r"array\((\[[^\]]*\])\)", r"\1", repr(value))


def _unit_group(description: str) -> list[str]:
    """The units a description names in parentheses: ``(m)``, ``(N·m/rad, N·m·s/rad)``."""
    for group in re.findall(r"\(([^()]*)\)", description):
        parts = [p.strip() for p in group.split(",")]
        if parts and all(p in _UNITS for p in parts):
            return parts
    return []


def _unit(name: str, description: str) -> str:
    if parts := _unit_group(description):
        return ", ".join(parts)
    head = re.split(r"[,;]", description, maxsplit=1)[0].strip()
    if head in _UNITS:
        return head
    for suffix, unit in _SUFFIX_UNITS:
        if name.endswith(suffix):
            return unit
    return ""


def _split_valid(note: str) -> tuple[str, str]:
    """A docstring's ``... Valid: range.`` note split off its description."""
    description, _, valid = note.partition("Valid:")
    return description.strip(), valid.strip().rstrip(".")


def _first_line(doc: str | None) -> str:
    return (doc or "").strip().split("\n\n")[0].replace("\n", " ").strip()


def _field_notes(cls: type) -> dict[str, str]:
    """Each field's comment (the lines above it and the end of its line) or its entry in the
    class docstring's ``Attributes:``."""
    return _field_comments(cls)[0]


def _field_comments(cls: type) -> tuple[dict[str, str], dict[str, str]]:
    """The fields' notes (see :func:`_field_notes`), and the units of fields that share one
    comment above them: ``# PD gains (N·m/rad, N·m·s/rad)`` over ``kp`` and ``kd`` gives
    each its own unit, in order."""
    notes = _docstring_attributes(cls.__doc__ or "")
    units: dict[str, str] = {}
    try:
        lines, _ = inspect.getsourcelines(cls)
    except (OSError, TypeError):
        return notes, units
    source = textwrap.dedent("".join(lines))
    comments = {}  # line number -> comment text
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            comments[token.start[0]] = (token.start[1], token.string.lstrip("#").strip())
    code_lines = source.splitlines()
    (class_node,) = ast.parse(source).body
    group: tuple[str, list[str], int] | None = None  # (note, units, line after the last)
    for node in class_node.body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            group = None
            continue
        name = node.target.id
        above = []
        line = node.lineno - 1
        while line in comments and code_lines[line - 1].lstrip().startswith("#"):
            above.insert(0, comments[line][1])
            line -= 1
        trailing = comments.get(node.end_lineno, (0, ""))[1]
        text = " ".join(above + ([trailing] if trailing else []))
        if not text and group is not None and node.lineno == group[2] and group[1]:
            notes[name], units[name] = group[0], group[1].pop(0)
            group = (group[0], group[1], node.end_lineno + 1)
            continue
        group = None
        if text:
            notes[name] = text
            parts = _unit_group(text)
            if above and len(parts) > 1:
                units[name] = parts.pop(0)
                group = (text, parts, node.end_lineno + 1)
    return notes, units


def _docstring_attributes(doc: str) -> dict[str, str]:
    """``name: text`` entries of a Google-style ``Attributes:`` block."""
    doc = inspect.cleandoc(doc)
    _, found, block = doc.partition("Attributes:\n")
    if not found:
        return {}
    notes: dict[str, str] = {}
    name = None
    for line in block.splitlines():
        match = re.match(r"^    (\w+): ?(.*)$", line)
        if match:
            name = match.group(1)
            notes[name] = match.group(2).strip()
        elif line.startswith("        ") and name:
            notes[name] += " " + line.strip()
        elif line.strip():
            break
    return notes


# ---------------------------------------------------------------------------
# Valid ranges from the checks that validate_scenario runs.


def _add_valid_ranges(sections: list[Section]) -> None:
    from station import scenario as scenario_module

    by_key = {_unindexed(k.key): k for s in sections for k in s.keys}
    for section_name, function in _section_checks(scenario_module.validate_scenario):
        for key, valid in _checks_in(function, env={}, depth=0, seen=set()):
            full = f"{section_name}.{key}" if section_name else key
            row = _row_for(full, by_key)
            if row is not None and not any(valid in v for v in row.valid):
                row.valid.append(valid)


def _row_for(key: str, by_key: dict[str, Key]) -> Key | None:
    """The row of a checked key: itself, or the nearest listed key above it
    (``bin.pose.base_frame`` is part of ``bin.pose``)."""
    key = _unindexed(key)
    while key:
        if key in by_key:
            return by_key[key]
        key = key.rpartition(".")[0]
    return None


def _unindexed(key: str) -> str:
    return re.sub(r"\[[^\]]*\]", "", key)


def _section_checks(validate: typing.Callable) -> list[tuple[str, typing.Callable]]:
    """(section, check function) from validate_scenario's ``sections`` table."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(validate)))
    pairs = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Assign) and isinstance(node.value, ast.Tuple)):
            continue
        if not any(isinstance(t, ast.Name) and t.id == "sections" for t in node.targets):
            continue
        for item in node.value.elts:
            name, check = item.elts
            if isinstance(check, ast.Lambda) and isinstance(check.body, ast.Call):
                check = check.body.func
            function = validate.__globals__.get(getattr(check, "id", ""))
            if inspect.isfunction(function):
                pairs.append((name.value, function))
    return pairs


def _checks_in(function: typing.Callable, *, env: dict[str, typing.Any], depth: int,
               seen: set) -> list[tuple[str, str]]:
    """(key, valid range) of every check call in a function and the project functions it
    calls, with loop variables and constant arguments bound to their values."""
    if function in seen or depth > 3:
        return []
    seen = seen | {function}
    tree = ast.parse(textwrap.dedent(inspect.getsource(function)))
    for node in ast.walk(tree):  # Constants the function imports locally.
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            module = importlib.import_module(node.module)
            env = {**{a.asname or a.name: getattr(module, a.name, None) for a in node.names},
                   **env}
    found: list[tuple[str, str]] = []

    def visit(node: ast.AST, env: dict[str, typing.Any], prefix: str = "") -> None:
        if isinstance(node, ast.Try) and (inner := _reraise_prefix(node, env)) is not None:
            for child in node.body:
                visit(child, env, prefix + inner)
            return
        if isinstance(node, ast.For) and isinstance(node.target, ast.Name) and isinstance(
                node.iter, ast.Tuple | ast.List) and all(
                isinstance(e, ast.Constant) and isinstance(e.value, str) for e in node.iter.elts):
            for element in node.iter.elts:
                for child in node.body:
                    visit(child, {**env, node.target.id: element.value}, prefix)
            return
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            found.extend((prefix + key, valid)
                         for key, valid in _check_call(node, function, env, depth, seen))
        for child in ast.iter_child_nodes(node):
            visit(child, env, prefix)

    visit(tree, env)
    return found


def _reraise_prefix(node: ast.Try, env: dict[str, typing.Any]) -> str | None:
    """The key prefix a ``try`` adds when it re-raises a section's ConfigProblem under its
    own key (``raise ConfigProblem(f"families[{i}].{problem.key}", ...)``), else None."""
    for handler in node.handlers:
        for sub in ast.walk(handler):
            if not (isinstance(sub, ast.Call) and getattr(sub.func, "id", "") == "ConfigProblem"
                    and sub.args and isinstance(sub.args[0], ast.JoinedStr)):
                continue
            *head, last = sub.args[0].values
            if isinstance(last, ast.FormattedValue) and isinstance(
                    last.value, ast.Attribute) and last.value.attr == "key":
                return _string(ast.JoinedStr(values=head), env)
    return None


def _check_call(node: ast.Call, function: typing.Callable, env: dict[str, typing.Any],
                depth: int, seen: set) -> list[tuple[str, str]]:
    name = node.func.id
    callee = function.__globals__.get(name)
    key = _string(node.args[0], env) if node.args else None
    if name in _CHECK_RANGES and key:
        return [(key, _CHECK_RANGES[name])]
    if name == "value_range" and key:
        low = next((k.value for k in node.keywords if k.arg == "low"), None)
        low_text = _default_text(low.value) if isinstance(low, ast.Constant) else "0"
        return [(key, f"[min, max] with {low_text} <= min <= max")]
    if name == "one_of" and key and len(node.args) > 2:
        choices = _evaluate(node.args[2], function, env)
        text = ", ".join(choices) if choices is not None else ast.unparse(node.args[2])
        return [(key, f"one of: {text}")]
    if name == "ConfigProblem" and key and len(node.args) > 1:
        message = _message(node.args[1], function, env)
        return [(key, message)] if message else []
    if inspect.isfunction(callee) and callee.__module__.split(".")[0] in (
            "station", "planning", "perception"):
        params = inspect.signature(callee).parameters
        bound = dict(zip(params, (_evaluate(a, function, env) for a in node.args),
                         strict=False))
        bound |= {k.arg: _evaluate(k.value, function, env) for k in node.keywords if k.arg}
        bound = {k: v for k, v in bound.items() if v is not None}
        return _checks_in(callee, env=bound, depth=depth + 1, seen=seen)
    return []


# Calls a constant expression in a check may make (``tuple(MODES)``, ``", ".join(KINDS)``).
_PURE_CALLS = {"tuple", "list", "sorted", "join", "str", "len"}


def _evaluate(node: ast.AST, function: typing.Callable, env: dict[str, typing.Any]):
    """The value of a constant expression (literals, bound names, module constants), else
    None."""
    for sub in ast.walk(node):
        if isinstance(sub, ast.Call):
            called = sub.func.attr if isinstance(sub.func, ast.Attribute) else getattr(
                sub.func, "id", "")
            if called not in _PURE_CALLS:
                return None
    try:
        value = eval(compile(ast.Expression(node), "<check>", "eval"),
                     dict(function.__globals__), dict(env))
    except Exception:
        return None
    return None if callable(value) or inspect.ismodule(value) else value


def _string(node: ast.AST, env: dict[str, typing.Any]) -> str | None:
    """A key argument's text: a string, a bound name or an f-string of those
    (other parts, such as ``[{i}]``, become ``[]``)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.Name):
        value = env.get(node.id)
        return value if isinstance(value, str) else None
    if isinstance(node, ast.JoinedStr):
        parts = []
        for value in node.values:
            if isinstance(value, ast.Constant):
                parts.append(str(value.value))
            elif isinstance(value.value, ast.Name) and isinstance(env.get(value.value.id), str):
                parts.append(env[value.value.id])
            else:
                parts.append("")
        return "".join(parts)
    return None


_UNRESOLVED = "\x00"


def _message(node: ast.AST, function: typing.Callable, env: dict[str, typing.Any]) -> str:
    """What a ConfigProblem message expects, without the ``got ...`` part and anything
    that depends on the value checked."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        text = node.value
    elif isinstance(node, ast.JoinedStr):
        text = "".join(_formatted(v, function, env) for v in node.values)
    else:
        return ""
    text = re.split(r",? (?:got|but) ", text, maxsplit=1)[0]
    text = text.split(_UNRESOLVED, 1)[0].strip().rstrip(":,( ")
    if not text.startswith("expected ") or text.endswith((" at most", " in", " than")):
        return ""
    return text.removeprefix("expected ")


def _formatted(part: ast.AST, function: typing.Callable, env: dict[str, typing.Any]) -> str:
    if isinstance(part, ast.Constant):
        return str(part.value)
    value = _evaluate(part.value, function, env)
    if value is None:
        return _UNRESOLVED
    spec = part.format_spec
    if isinstance(spec, ast.JoinedStr) and all(isinstance(v, ast.Constant) for v in spec.values):
        return format(value, "".join(v.value for v in spec.values))
    return str(value)


# ---------------------------------------------------------------------------
# The text.


def reference_markdown() -> str:
    """The reference as Markdown (what docs/scenario.md holds)."""
    out = [
        "# Scenario reference",
        "",
        "Generated from the code by `python -m station.reference --out docs/scenario.md`;",
        "do not edit by hand. Every key is optional: a scenario YAML file sets only the",
        "keys it changes. Poses (`pose`) use Drake's schema: `translation: [x, y, z]`",
        "(m) and `rotation: !Rpy { deg: [r, p, y] }`. Valid ranges are the checks",
        "`station.scenario.validate_scenario` runs when the file loads; a value",
        "outside them stops the run with one line naming the file and the key.",
        "",
    ]
    for section in collect_sections():
        heading = f"`{section.name}`" if section.name else "Top level"
        out += [f"## {heading}", "", section.title, ""]
        if section.drake:
            out += [f"Drake's own `{section.drake}`; the meaning of each key is in Drake's "
                    f"documentation ({DRAKE_DOCS}).", ""]
        out += ["| key | type | default | unit | valid | description |",
                "|---|---|---|---|---|---|"]
        for k in section.keys:
            cells = [f"`{k.key}`", k.type, k.default, k.unit, "; ".join(k.valid),
                     "" if section.drake else k.description]
            out.append("| " + " | ".join(_cell(c) for c in cells) + " |")
        out.append("")
    return "\n".join(out)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m station.reference", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--out", default=None, metavar="FILE",
                        help="write the reference to FILE (e.g. docs/scenario.md) instead of "
                             "printing it")
    args = parser.parse_args(argv)
    text = reference_markdown()
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
