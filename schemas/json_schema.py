"""JSON Schema of every procedure's request and reply, generated from the pydantic models.

One definition of each fact: the limits, defaults, descriptions and discriminator tags in the
schema are those of :mod:`magician.schemas.messages`, read from :data:`PROCEDURES`, so a field added
there appears here (and in ``docs/schema/``) without being written twice. The payloads travel as
msgpack, not JSON: an array is a ``{dtype, shape, data}`` map whose ``data`` is msgpack ``bin``
(``"format": "binary"`` below), everything else maps to JSON one to one.

Regenerate the committed files after changing a wire model::

    python -m magician.schemas.json_schema --out docs/schema

(``--check`` instead says whether they are up to date; ``tests/test_strict_wire.py`` does the same).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from .errors import ErrorBody
from .geometry import ENCODED_ARRAY_SCHEMA
from .keys import ROOT, SESSION_PROCEDURES, VERSION_CHUNK
from .messages import PROCEDURES
from .version import PROTOCOL_VERSION

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
REGENERATE = "python -m magician.schemas.json_schema --out docs/schema"
"""The command that rewrites the committed schema files."""


def model_schema(model: type[BaseModel]) -> dict[str, Any]:
    """The JSON Schema of ``model`` as the receiving side validates it (``mode="validation"``), with
    the encoded-array map as one shared ``$defs/EncodedArray`` instead of a copy per array field."""
    schema = model.model_json_schema(mode="validation")
    schema = _share_encoded_array(schema)
    if _uses_encoded_array(schema):
        schema.setdefault("$defs", {})["EncodedArray"] = ENCODED_ARRAY_SCHEMA
        schema["$defs"] = dict(sorted(schema["$defs"].items()))
    return {"$schema": JSON_SCHEMA_DIALECT, **schema}


def procedure_key(procedure: str) -> str:
    """The key expression a procedure is called on, with placeholders for the names."""
    if procedure in SESSION_PROCEDURES:
        return f"{ROOT}/<planner>/{VERSION_CHUNK}/sessions/<session_id>/{procedure}"
    return f"{ROOT}/<planner>/{VERSION_CHUNK}/{procedure}"


def procedure_schemas() -> dict[str, dict[str, Any]]:
    """Procedure name -> ``{procedure, protocol_version, key, request, reply, error}``: the JSON Schema
    of the request body, of the reply body and of the ``reply_err`` body, for every procedure of
    :data:`PROCEDURES` in its order. Plain dicts, lists, strings, numbers and booleans only (safe to
    pack as msgpack and to dump as JSON); what the ``schema`` procedure returns."""
    error = model_schema(ErrorBody)
    return {
        name: {
            "procedure": name,
            "protocol_version": PROTOCOL_VERSION,
            "key": procedure_key(name),
            "request": model_schema(request),
            "reply": model_schema(reply),
            "error": error,
        }
        for name, (request, reply) in PROCEDURES.items()
    }


def schema_files() -> dict[str, str]:
    """File name -> text of every file of ``docs/schema/``: one ``<procedure>.json`` each and an index."""
    schemas = procedure_schemas()
    files = {f"{name}.json": _dump(entry) for name, entry in schemas.items()}
    files["README.md"] = _index(schemas)
    return files


def write_schema_files(out: Path) -> list[Path]:
    """Write :func:`schema_files` into ``out`` (created if needed); remove the ``.json`` files of
    procedures that no longer exist. Returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    files = schema_files()
    for stale in sorted(out.glob("*.json")):
        if stale.name not in files:
            stale.unlink()
    written = []
    for name, text in files.items():
        path = out / name
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return written


def stale_schema_files(out: Path) -> list[str]:
    """Names of the files in ``out`` that differ from what the models generate (missing, changed,
    or left over from a removed procedure); empty when ``out`` is up to date."""
    files = schema_files()
    stale = [name for name, text in files.items()
             if not (out / name).is_file() or (out / name).read_text(encoding="utf-8") != text]
    stale += [path.name for path in sorted(out.glob("*.json")) if path.name not in files]
    return stale


def _dump(value: Any) -> str:
    # allow_nan=False: a NaN or inf default would not be JSON; insertion order, not sorted keys, so
    # properties read in field order.
    return json.dumps(value, indent=2, ensure_ascii=False, allow_nan=False) + "\n"


def _index(schemas: dict[str, dict[str, Any]]) -> str:
    lines = [
        "# Wire schema of the MAGICIAN planner (generated)",
        "",
        f"JSON Schema ({JSON_SCHEMA_DIALECT}) of every procedure's request, reply and error body, protocol "
        f"version {PROTOCOL_VERSION}. Payloads are msgpack maps; an array is an `EncodedArray` map whose `data` "
        "is msgpack `bin`. Validation is strict (no string-to-number or number-to-bool coercion, no NaN or "
        "infinity in number fields; an integer is accepted where a number is expected).",
        "",
        f"Generated by `{REGENERATE}` from `magician.schemas`; do not edit by hand. A running planner returns the "
        "same content from its `schema` procedure.",
        "",
        "| procedure | key | request | reply |",
        "|---|---|---|---|",
    ]
    for name, entry in schemas.items():
        request, reply = entry["request"]["title"], entry["reply"]["title"]
        lines.append(f"| [`{name}`]({name}.json) | `{entry['key']}` | `{request}` | `{reply}` |")
    return "\n".join(lines) + "\n"


_LABELS = ("title", "description")


def _share_encoded_array(node: Any) -> Any:
    """``node`` with every copy of the encoded-array schema (pydantic puts a field's description
    into it) replaced by a ``$ref`` that keeps the field's own description."""
    if isinstance(node, dict):
        if _without_labels(node) == _without_labels(ENCODED_ARRAY_SCHEMA):
            own = node.get("description")
            return {"$ref": "#/$defs/EncodedArray",
                    **({"description": own} if own and own != ENCODED_ARRAY_SCHEMA["description"] else {})}
        return {key: _share_encoded_array(value) for key, value in node.items()}
    if isinstance(node, list):
        return [_share_encoded_array(value) for value in node]
    return node


def _without_labels(node: dict[str, Any]) -> dict[str, Any]:
    return {key: value for key, value in node.items() if key not in _LABELS}


def _uses_encoded_array(node: Any) -> bool:
    if isinstance(node, dict):
        return node.get("$ref") == "#/$defs/EncodedArray" or any(_uses_encoded_array(v) for v in node.values())
    if isinstance(node, list):
        return any(_uses_encoded_array(v) for v in node)
    return False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m magician.schemas.json_schema",
        description="Write the JSON Schema of every planner procedure (one file each, and an index) into a folder.",
    )
    parser.add_argument("--out", type=Path, default=Path("docs/schema"), help="folder to write (default: docs/schema)")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if the folder is not up to date")
    args = parser.parse_args(argv)
    if args.check:
        stale = stale_schema_files(args.out)
        if stale:
            print(f"{args.out}: out of date ({', '.join(stale)}); regenerate with: {REGENERATE}", file=sys.stderr)
            return 1
        print(f"{args.out}: up to date")
        return 0
    written = write_schema_files(args.out)
    print(f"wrote {len(written)} files to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
