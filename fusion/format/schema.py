"""The file format's shared rules: header, values, JSON Schema, JSON paths, poses.

Every reader of :mod:`fusion.format` runs a document through the same steps and reports
the *first* problem, in this order:

1. the header: a JSON object with the right ``format`` and ``version``;
2. values: no NaN / Infinity (Python's json accepts them, JSON does not), no key
   given twice, no integer beyond float range;
3. structure: the JSON Schema in ``fusion/format/schemas/`` (types, required keys,
   unknown keys, vector lengths, sign of sigmas and intrinsics); of several violations
   the first in document order is reported (jsonschema's ``best_match`` with that key).

Every failure is a :class:`~fusion.errors.SetFormatError` naming the file, the JSON path
(``measurements[12].joints``), the value found and what was expected.
"""

from __future__ import annotations

import copy
import json
import math
import re
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from functools import cache
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
from jsonschema import Draft202012Validator, validators
from jsonschema.exceptions import best_match
from referencing import Registry, Resource
from referencing.jsonschema import DRAFT202012

from fusion.errors import FusionError, SetFormatError
from fusion.format.records import PoseRecord, Vector
from fusion.geometry import quaternion_wxyz_from_rot, rot_from_rpy_zyx, rpy_zyx_from_rot

SET_FORMAT = "calibration-set"
RESULT_FORMAT = "calibration-result"
FORMAT_VERSION = 1

QUATERNION_TOLERANCE = 1e-6
"""A quaternion whose norm is off 1 by more than this is an error, not normalised."""

# A quaternion this close to unit norm is kept bit for bit, so that reading a file
# this module wrote gives back exactly the same numbers (normalising again could
# change the last bit).
_UNIT_EXACT = 1e-14

_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")

Parts = tuple[str | int, ...]


# -- errors and JSON paths ---------------------------------------------------------


def json_path(parts: Iterable[str | int]) -> str:
    """A JSON path as shown in messages: ``measurements[12].joints``, ``sensors.camera.sigma_area``.

    Keys that are not identifier-like are quoted: ``sensors["my camera"].type``.
    """
    text = ""
    for part in parts:
        if isinstance(part, int):
            text += f"[{part}]"
        elif _IDENTIFIER.fullmatch(part):
            text += f".{part}" if text else part
        else:
            text += f"[{json.dumps(part)}]"
    return text


def format_error(
    problem: str,
    file: str | Path | None,
    parts: Parts,
    value: Any = None,
    expected: str | None = None,
    *,
    cls: type[FusionError] = SetFormatError,
    show_value: bool = True,
) -> FusionError:
    return cls(
        problem,
        file=file,
        path=json_path(parts) or None,
        value=value,
        expected=expected,
        show_value=show_value,
    )


def _walk(doc: Any) -> Iterator[tuple[Parts, Any]]:
    """Every node of a JSON document with its path, in document order (no recursion)."""
    stack: list[tuple[Parts, Any]] = [((), doc)]
    while stack:
        parts, node = stack.pop()
        yield parts, node
        if isinstance(node, dict):
            children = [((*parts, k), v) for k, v in node.items()]
        elif isinstance(node, list):
            children = [((*parts, i), v) for i, v in enumerate(node)]
        else:
            continue
        stack.extend(reversed(children))


def check_values(doc: Any, file: str | Path | None) -> None:
    """No key twice in one object, no NaN / Infinity, no integer too large for a float."""
    for parts, node in _walk(doc):
        for key in getattr(node, "duplicates", ()):
            raise format_error(
                "key given more than once", file, (*parts, key), key, "each key once"
            )
        if isinstance(node, float) and not math.isfinite(node):
            raise format_error(
                "non-finite number",
                file,
                parts,
                node,
                "a finite number (NaN and Infinity are not JSON)",
            )
        if isinstance(node, int) and not isinstance(node, bool) and not _fits_float(node):
            raise format_error("number too large", file, parts, node, "a number within float range")


def _fits_float(n: int) -> bool:
    try:
        float(n)
    except OverflowError:
        return False
    return True


def check_header(
    doc: Any, file: str | Path | None, fmt: str, *, versions: Sequence[int] = (FORMAT_VERSION,)
) -> None:
    """The document is an object with ``"format": fmt`` and a ``"version"`` of ``versions``."""
    newest = max(versions)
    if not isinstance(doc, dict):
        raise format_error(
            "the top level is not a JSON object",
            file,
            (),
            doc,
            f'an object {{"format": "{fmt}", "version": {newest}, ...}}',
        )
    if "format" not in doc:
        raise format_error(
            "missing required key", file, ("format",), None, json.dumps(fmt), show_value=False
        )
    if not isinstance(doc["format"], str) or doc["format"] != fmt:
        raise format_error(f"not a {fmt} file", file, ("format",), doc["format"], json.dumps(fmt))
    wanted = " or ".join(str(v) for v in versions)
    if "version" not in doc:
        raise format_error(
            "missing required key", file, ("version",), None, wanted, show_value=False
        )
    got = doc["version"]
    if type(got) is not int or got not in versions:
        raise format_error("unsupported format version", file, ("version",), got, wanted)


# -- JSON Schema -------------------------------------------------------------------


def _is_integer(checker: Any, instance: Any) -> bool:
    """JSON integers only: ``640``, not ``640.0`` nor ``true``."""
    return isinstance(instance, int) and not isinstance(instance, bool)


_Validator = validators.extend(
    Draft202012Validator,
    type_checker=Draft202012Validator.TYPE_CHECKER.redefine("integer", _is_integer),
)

# Ties at one path: the unknown key first (a misspelt key also makes a key "missing").
_PRIORITY = {"type": 0, "additionalProperties": 1, "required": 2}


@cache
def _schema(name: str) -> dict[str, Any]:
    path = Path(__file__).resolve().parent / "schemas" / f"{name}.schema.json"
    return json.loads(path.read_text(encoding="utf-8"))


def json_schema(name: str) -> dict[str, Any]:
    """A copy of the JSON Schema ``fusion/format/schemas/<name>.schema.json``.

    ``name`` is ``"calibration-set"`` or ``"calibration-result"``. The schema covers the
    structure only; its description lists the rules :mod:`fusion.format` checks on top.
    """
    return copy.deepcopy(_schema(name))


def _uri(name: str) -> str:
    return f"urn:fusion:{name}"


@cache
def _registry(name: str) -> Registry:
    """The schema as a ``referencing`` resource, so a definition can be validated alone."""
    resource = Resource.from_contents(_schema(name), default_specification=DRAFT202012)
    return Registry().with_resource(_uri(name), resource)


def _definition_ref(name: str, definition: str) -> dict[str, Any]:
    return {"$ref": f"{_uri(name)}#/$defs/{definition}"}


@cache
def schema_validator(name: str, definition: str | None = None) -> Any:
    """A validator for a schema, or for one of its ``$defs`` (a reading type)."""
    if definition is None:
        return _Validator(_schema(name))
    return _Validator(_definition_ref(name, definition), registry=_registry(name))


@cache
def fast_validator(name: str, definition: str | None = None) -> Callable[[Any], Any]:
    """A compiled (fastjsonschema) check of a schema or one of its definitions: the fast
    path for valid input.

    Readings arrive one by one in ``fusion stream``, where jsonschema's interpreted
    validation would cost more than the rest of a line's work; reading the paper
    experiment's set took 12.3 ms with it, 2.8 ms with this. Only this check's yes is
    used; any no is re-checked by jsonschema, whose errors name the path and the rule, so
    the messages never depend on this compiler.
    """
    import fastjsonschema

    # Compiled with its references resolved in place: fastjsonschema's own $ref calls
    # cost 3-4 us a reading, more than the rest of the check.
    resolver = _registry(name).resolver()
    if definition is None:
        resolved = resolver.lookup(_uri(name))
    else:
        resolved = resolver.lookup(_definition_ref(name, definition)["$ref"])
    contents = {k: v for k, v in resolved.contents.items() if k != "$defs"}
    return _compiled(_inlined(contents, resolved.resolver), fastjsonschema)


def _compiled(definition: dict[str, Any], fastjsonschema: Any) -> Callable[[Any], Any]:
    """fastjsonschema's ``compile`` with this format's integers: a float is never one (as
    :data:`_Validator` has it; JSON Schema since draft 6 calls 5.0 an integer). Where the
    generator is not the one this was written against, every check says no, and
    jsonschema decides alone (slower, never wrong)."""
    try:
        from fastjsonschema.draft2019 import CodeGeneratorDraft2019
        from fastjsonschema.ref_resolver import RefResolver

        class StrictIntegers(CodeGeneratorDraft2019):
            def generate_type(self) -> None:
                types = self._definition["type"]
                types = types if isinstance(types, list) else [types]
                if "integer" in types and "number" not in types:
                    with self.l("if isinstance({variable}, float):"):
                        self.exc("{name} must be integer", rule="type")
                super().generate_type()

        resolver = RefResolver.from_schema(definition, handlers={}, store={})
        generator = StrictIntegers(definition, resolver=resolver)
        state = generator.global_state
        exec(generator.func_code, state)  # what fastjsonschema.compile does with its code
        return state[resolver.get_scope_name()]
    except Exception:  # any failure to compile: jsonschema alone, which is always right

        def say_no(_: Any) -> None:
            raise fastjsonschema.JsonSchemaException("not compiled")

        return say_no


def _inlined(node: Any, resolver: Any) -> Any:
    """``node`` with every ``{"$ref": ...}`` replaced by what ``resolver`` finds there."""
    if isinstance(node, dict):
        if set(node) == {"$ref"}:
            resolved = resolver.lookup(node["$ref"])
            return _inlined(resolved.contents, resolved.resolver)
        return {key: _inlined(value, resolver) for key, value in node.items()}
    if isinstance(node, list):
        return [_inlined(value, resolver) for value in node]
    return node


class _EarliestFirst:
    """A sort key under which ``max`` is the error first in document order."""

    def __init__(self, instance: Any, error: Any) -> None:
        self.order = _document_order(instance, error)

    def __lt__(self, other: _EarliestFirst) -> bool:
        return other.order < self.order

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _EarliestFirst) and self.order == other.order

    __hash__ = None  # type: ignore[assignment]


def _document_order(instance: Any, error: Any) -> tuple[list[int], int]:
    key = []
    node = instance
    for part in error.absolute_path:
        key.append(list(node).index(part) if isinstance(node, dict) else part)
        node = node[part]
    return key, _PRIORITY.get(error.validator, len(_PRIORITY))


def check_schema(validator: Any, instance: Any, file: str | Path | None, base: Parts = ()) -> None:
    """Raise the first schema violation in document order (ties: an unknown key first)."""
    first = best_match(
        validator.iter_errors(instance), key=lambda error: _EarliestFirst(instance, error)
    )
    if first is not None:
        raise _schema_error(first, file, base)


def check_document(
    name: str,
    instance: Any,
    file: str | Path | None,
    definition: str | None = None,
    base: Parts = (),
) -> None:
    """Raise the first violation of schema ``name`` (or of its ``definition``) in document
    order; valid input passes the compiled check (:func:`fast_validator`) alone.

    A whole document's compiled check costs ~60 ms to build, jsonschema's check of one
    paper-size set ~10 ms, the compiled one 0.5 ms: the first
    :data:`DOCUMENTS_BEFORE_COMPILING` documents of a kind in a process are checked by
    jsonschema, the later ones (a fleet's worker, a campaign) by the compiled check. A
    reading's check is small and always compiled.
    """
    key = (name, definition)
    if definition is None and _documents_checked[key] < DOCUMENTS_BEFORE_COMPILING:
        _documents_checked[key] += 1
        check_schema(schema_validator(name, definition), instance, file, base)
    elif not passes(fast_validator(name, definition), instance):
        check_schema(schema_validator(name, definition), instance, file, base)


#: Whole documents of a kind a process checks with jsonschema before it builds the compiled
#: check: where the ~60 ms of building it are repaid (~10 ms saved a document).
DOCUMENTS_BEFORE_COMPILING = 6
#: Whole documents checked so far in this process, per schema (:func:`check_document`).
_documents_checked: Counter[tuple[str, str | None]] = Counter()


def passes(fast_check: Callable[[Any], Any], instance: Any) -> bool:
    """Whether a compiled check (:func:`fast_validator`) accepts ``instance``."""
    import fastjsonschema

    try:
        fast_check(instance)
    except fastjsonschema.JsonSchemaException:
        return False
    return True


def _schema_error(error: Any, file: str | Path | None, base: Parts) -> FusionError:
    """A jsonschema error as a SetFormatError with the JSON path, value and expectation."""
    parts: Parts = (*base, *error.absolute_path)
    keyword, instance, sub = error.validator, error.instance, error.schema
    expected = sub.get("description")
    if keyword == "additionalProperties":
        allowed = list(sub.get("properties", {}))
        extra = next(k for k in instance if k not in allowed)
        return format_error(
            "unknown key", file, (*parts, extra), extra, f"one of the keys {allowed}"
        )
    if keyword == "required":
        missing = next(k for k in error.validator_value if k not in instance)
        return format_error(
            "missing required key",
            file,
            (*parts, missing),
            expected=f"the required keys {sub['required']}",
            show_value=False,
        )
    if keyword in ("minItems", "maxItems"):
        problem = "empty list" if not instance else f"wrong length ({len(instance)} items)"
        return format_error(problem, file, parts, instance, expected)
    problems = {
        "type": "wrong type",
        "const": "unsupported value",
        "enum": "unsupported value",
        "exclusiveMinimum": "out of range",
        "minimum": "out of range",
        "minLength": "empty string",
        "minProperties": "empty object",
    }
    problem = problems.get(keyword, f"invalid value ({keyword})")
    return format_error(
        problem, file, parts, instance, expected or f"{keyword} {error.validator_value!r}"
    )


def finite_number(value: Any) -> bool:
    """A JSON number that is a finite float (not a bool, NaN, Infinity or a huge integer)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    return abs(value) < 1e308 if isinstance(value, int) else math.isfinite(value)


def floats(values: Iterable[Any]) -> Vector:
    """A tuple of Python floats (how records hold vectors)."""
    return tuple(float(v) for v in values)


def unit_quaternion(values: Sequence[float], parts: Parts, file: str | Path | None) -> Vector:
    """``[w, x, y, z]`` normalised; a norm off 1 by more than QUATERNION_TOLERANCE is an error."""
    q = floats(values)
    norm = math.hypot(*q)
    if not abs(norm - 1.0) <= QUATERNION_TOLERANCE:
        raise format_error(
            f"quaternion norm {norm:.9g} is not 1",
            file,
            parts,
            list(values),
            f"a unit quaternion [w, x, y, z] (|norm - 1| <= {QUATERNION_TOLERANCE:g})",
        )
    if abs(norm - 1.0) <= _UNIT_EXACT:
        return q
    return tuple(c / norm for c in q)


def orientation(obj: dict, parts: Parts, file: str | Path | None) -> Vector | None:
    """The unit quaternion ``[w, x, y, z]`` of ``orientation_wxyz`` or ``rpy_zyx``, or None."""
    if "orientation_wxyz" in obj:
        return unit_quaternion(obj["orientation_wxyz"], (*parts, "orientation_wxyz"), file)
    if "rpy_zyx" in obj:  # R = Rz(phi) Ry(theta) Rx(psi), paper eq. (2)
        return floats(quaternion_wxyz_from_rot(rot_from_rpy_zyx(obj["rpy_zyx"])))
    return None


def pose_record(obj: dict, parts: Parts, file: str | Path | None) -> PoseRecord:
    """A pose object (position + one orientation key) as a :class:`PoseRecord`."""
    q = orientation(obj, parts, file)
    if q is None:
        raise format_error(
            "pose has no orientation", file, parts, list(obj), "one of orientation_wxyz, rpy_zyx"
        )
    return PoseRecord(floats(obj["position"]), q)


def pose_to_dict(pose: PoseRecord | gtsam.Pose3, *, rpy: bool = False) -> dict[str, Any]:
    """A pose as every file of the library writes it (sets, results, the comparison's
    ``results.json``, a replan's summary): ``position`` [m] and ``orientation_wxyz``, and
    with ``rpy`` also ``rpy_zyx`` ``[phi, theta, psi]`` [rad], ``R = Rz(phi) Ry(theta)
    Rx(psi)`` (a reader's convenience; the quaternion is the pose)."""
    record = pose if isinstance(pose, PoseRecord) else PoseRecord.from_pose3(pose)
    obj: dict[str, Any] = {
        "position": list(floats(record.position)),
        "orientation_wxyz": list(floats(record.orientation_wxyz)),
    }
    if rpy:
        obj["rpy_zyx"] = list(floats(rpy_zyx_from_rot(record.pose3().rotation())))
    return obj


def json_floats(values: Any) -> Any:
    """A number or an array (any shape, units kept) as a float or nested lists of floats,
    NaN and infinities as None (JSON has neither)."""
    array = np.asarray(values, dtype=float)
    if array.ndim == 0:
        value = float(array)
        return value if math.isfinite(value) else None
    return [json_floats(v) for v in array]
