"""The manual's generated pages, written at build time from the code so they cannot drift.

MkDocs runs this file as a hook (``hooks:`` in ``mkdocs.yml``): ``on_files`` adds four
pages that exist only in the built site, never in git:

- ``reference/cli.md``: every ``clear-study`` subcommand and option, from the argparse
  parsers (``app.cli.build_parser``);
- ``reference/http-api.md``: every operation and schema of the HTTP API, from the
  OpenAPI schema of the real app (``app.main.create_app`` on a throwaway database with
  placeholder videos, in a temporary directory);
- ``reference/settings.md``: every environment variable, from ``app.core.config.Settings``;
- ``benchmarks.md``: ``BENCHMARKS.md`` at the repository root, as it is.

To read the pages without building the site:
``.venv/bin/python docs/hooks/reference.py OUT_DIR`` writes the same four files into OUT_DIR.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import typing
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
#: Width of the usage lines in the CLI reference (argparse would use the terminal's).
USAGE_WIDTH = 88


def cell(text: object) -> str:
    """``text`` as one Markdown table cell: one line, pipes escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


# --- the CLI -----------------------------------------------------------------------------------------


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def _option_row(action: argparse.Action, prog: str) -> str:
    name = ", ".join(f"`{s}`" for s in action.option_strings) or f"`{action.metavar or action.dest}`"
    takes = ""
    if action.nargs != 0:
        if action.choices is not None:
            takes = " \\| ".join(f"`{c}`" for c in action.choices)
        else:
            metavar = action.metavar or action.dest.upper()
            takes = f"`{' '.join(metavar) if isinstance(metavar, tuple) else metavar}`"
    default = ""
    if action.nargs != 0 and action.default not in (None, argparse.SUPPRESS) and action.option_strings:
        default = f"`{action.default}`"
    help_text = action.help or ""
    if "%" in help_text:
        help_text = help_text % {**vars(action), "prog": prog}
    return f"| {name} | {cell(takes)} | {cell(default)} | {cell(help_text)} |"


def cli_markdown() -> str:
    """Markdown of every subcommand of ``clear-study``: its description, usage and options."""
    from app.cli import build_parser

    parser = build_parser()
    lines = [
        "# Command line (`clear-study`)",
        "",
        "Generated from the argument parsers (`app.cli.build_parser`) when the manual is built.",
        "Every command prints the same text with `--help`. Bad input to any command gives one",
        "line on stderr and exit code 2.",
        "",
        "| command | what it does |",
        "|---|---|",
    ]
    commands = _subcommands(parser)
    for name, sub in commands.items():
        description = sub.description or ""
        lines.append(f"| [`{name}`](#{name}) | {cell(description[:1].upper() + description[1:])} |")
    for name, sub in commands.items():
        sub.formatter_class = lambda prog: argparse.HelpFormatter(prog, width=USAGE_WIDTH)
        description = (sub.description or "").rstrip(".")
        lines += ["", f"## `{name}` {{#{name}}}", "", description[:1].upper() + description[1:] + ".", "",
                  "```text", sub.format_usage().strip(), "```", ""]
        actions = [a for a in sub._actions if not isinstance(a, argparse._HelpAction)]
        if not actions:
            lines.append("No options.")
            continue
        lines += ["| option | value | default | meaning |", "|---|---|---|---|"]
        lines += [_option_row(a, sub.prog) for a in actions]
    return "\n".join(lines) + "\n"


# --- the HTTP API ------------------------------------------------------------------------------------


def openapi_schema() -> dict[str, Any]:
    """The OpenAPI schema of the app as ``clear-study serve`` builds it, from a throwaway instance
    per study mode (each serves only its own endpoints, app.modes): the union of their paths
    and schemas, each mode's from its example study."""
    from app.core.config import load_settings
    from app.main import create_app
    from app.modes import MODES
    from app.study_media import write_placeholder_media
    from pipeline.study import load_study

    merged: dict[str, Any] = {}
    for mode in MODES.values():
        with tempfile.TemporaryDirectory(prefix="clear-study-docs-") as tmp:
            study = load_study(mode.example_study)
            media = write_placeholder_media(study, Path(tmp) / "media")
            assets = mode.render.placeholder(study, Path(tmp) / "media") if mode.render is not None else None
            settings = load_settings(DATA_DIR=Path(tmp), ENVIRONMENT="development", ADMIN_TOKEN="docs-build-only",
                                     PSEUDONYM_SECRET="docs-build-only", DATABASE_URL=None, MEDIA_DIR=None)
            app = create_app(settings, study=study, media=media, assets=assets)
            try:
                schema = app.openapi()
            finally:
                app.state.engine.dispose()
        if not merged:
            merged = {**schema, "paths": {}, "components": {"schemas": {}}}
        merged["paths"].update(schema.get("paths", {}))
        merged["components"]["schemas"].update(schema.get("components", {}).get("schemas", {}))
    return merged


def _schema_type(schema: dict[str, Any]) -> str:
    if "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[-1]
        return f"[{name}](#{name.lower()})"
    if "anyOf" in schema or "oneOf" in schema:
        return " or ".join(_schema_type(s) for s in schema.get("anyOf", schema.get("oneOf")))
    if "enum" in schema:
        return " \\| ".join(f"`{json.dumps(v)}`" for v in schema["enum"])
    if "const" in schema:
        return f"`{json.dumps(schema['const'])}`"
    kind = schema.get("type", "any")
    if kind == "array":
        return f"array of {_schema_type(schema.get('items', {}))}"
    if kind == "object" and "additionalProperties" in schema and isinstance(schema["additionalProperties"], dict):
        return f"object of {_schema_type(schema['additionalProperties'])}"
    return f"{kind} ({schema['format']})" if "format" in schema else str(kind)


def _constraints(schema: dict[str, Any]) -> str:
    words = {"minimum": "≥", "maximum": "≤", "exclusiveMinimum": ">", "exclusiveMaximum": "<",
             "minLength": "length ≥", "maxLength": "length ≤", "pattern": "matches", "maxItems": "items ≤"}
    parts = [f"{word} `{schema[key]}`" for key, word in words.items() if key in schema]
    if "default" in schema:
        parts.append(f"default `{json.dumps(schema['default'])}`")
    return ", ".join(parts)


def _request_body(body: dict[str, Any]) -> list[str]:
    lines = []
    for media_type, content in body.get("content", {}).items():
        required = "required" if body.get("required") else "optional"
        lines.append(f"Request body ({required}): `{media_type}`, {_schema_type(content.get('schema', {}))}.")
    return lines


def openapi_markdown(schema: dict[str, Any]) -> str:
    """Markdown of every operation (by tag) and every component schema of an OpenAPI document."""
    info = schema.get("info", {})
    lines = [
        "# HTTP API",
        "",
        f"{info.get('title', 'The API')} {info.get('version', '')}, OpenAPI {schema.get('openapi', '')}.",
        "Generated from the app's OpenAPI schema (`app.main.create_app().openapi()`) when the manual is built.",
        "",
        "Participant endpoints authenticate with the session's own secret",
        "(`Authorization: Bearer SESSION_TOKEN`, returned by `POST /api/sessions`); admin endpoints with",
        "`Authorization: Bearer ADMIN_TOKEN` or the cookie set by `/admin/login`. An error is a 4xx",
        "whose JSON body has a one-line `detail`.",
    ]
    operations: dict[str, list[tuple[str, str, dict[str, Any]]]] = {}
    for path, item in schema.get("paths", {}).items():
        for method, op in item.items():
            if method in ("get", "put", "post", "delete", "patch"):
                operations.setdefault((op.get("tags") or ["other"])[0], []).append((method.upper(), path, op))
    for tag, ops in operations.items():
        lines += ["", f"## {tag}"]
        for method, path, op in ops:
            lines += ["", f"### `{method} {path}`", ""]
            if op.get("summary"):
                lines += [op["summary"] + ".", ""]
            if op.get("description"):
                lines += [op["description"].strip(), ""]
            params = op.get("parameters", [])
            if params:
                lines += ["| parameter | in | type | required | constraints | meaning |", "|---|---|---|---|---|---|"]
                for p in params:
                    s = p.get("schema", {})
                    lines.append(f"| `{p['name']}` | {p['in']} | {cell(_schema_type(s))} | "
                                 f"{'yes' if p.get('required') else 'no'} | {cell(_constraints(s))} | "
                                 f"{cell(p.get('description', s.get('description', '')))} |")
                lines.append("")
            if "requestBody" in op:
                lines += _request_body(op["requestBody"]) + [""]
            lines.append("Responses: " + "; ".join(
                f"**{code}** {r.get('description', '')}".rstrip() for code, r in op.get("responses", {}).items()) + ".")
    components = schema.get("components", {}).get("schemas", {})
    if components:
        lines += ["", "## Schemas"]
    for name, s in components.items():
        lines += ["", f"### {name} {{#{name.lower()}}}", ""]
        if s.get("description"):
            lines += [" ".join(s["description"].split()), ""]
        props = s.get("properties", {})
        if not props:
            lines.append(f"Type: {_schema_type(s)}.")
            continue
        required = set(s.get("required", []))
        lines += ["| field | type | required | constraints | meaning |", "|---|---|---|---|---|"]
        for field, p in props.items():
            lines.append(f"| `{field}` | {cell(_schema_type(p))} | {'yes' if field in required else 'no'} | "
                         f"{cell(_constraints(p))} | {cell(p.get('description', ''))} |")
    return "\n".join(lines) + "\n"


# --- settings ----------------------------------------------------------------------------------------


def _annotation(annotation: Any) -> str:
    """A field's type in words: ``int | None`` -> ``integer``, ``Literal["a", "b"]`` -> ```a` or `b```."""
    if typing.get_origin(annotation) is typing.Literal:
        return " or ".join(f"`{v}`" for v in typing.get_args(annotation))
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if args:  # X | None: unset is the default, said in the default column
        return " or ".join(_annotation(a) for a in args)
    words = {int: "integer", float: "number", bool: "`true` or `false`", str: "text", Path: "path"}
    return words.get(annotation, getattr(annotation, "__name__", str(annotation)))


def settings_markdown() -> str:
    """Markdown table of every field of ``app.core.config.Settings``: variable, type, default, meaning."""
    from app.core.config import Settings

    lines = [
        "# Settings",
        "",
        "The server reads its settings from environment variables (case-insensitive, no prefix;",
        "an empty value counts as unset). Generated from `app.core.config.Settings` when the manual",
        "is built. An invalid value stops `clear-study serve` with one line naming the variable",
        "(exit code 2).",
        "",
        "| variable | type | default | constraints | meaning |",
        "|---|---|---|---|---|",
    ]
    for name, field in Settings.model_fields.items():
        words = {"ge": "≥", "gt": ">", "le": "≤", "lt": "<", "pattern": "matches"}
        bounds = ", ".join(f"{word} `{getattr(m, key)}`" for m in field.metadata
                           for key, word in words.items() if getattr(m, key, None) is not None)
        default = "unset" if field.default is None else f"`{field.default}`"
        lines.append(f"| `{name}` | {cell(_annotation(field.annotation))} | {cell(default)} | "
                     f"{cell(bounds)} | {cell(field.description or '')} |")
    return "\n".join(lines) + "\n"


# --- benchmarks --------------------------------------------------------------------------------------


def benchmarks_markdown(root: Path = ROOT) -> str:
    """``BENCHMARKS.md`` with a line under its title saying where the page comes from."""
    text = (root / "BENCHMARKS.md").read_text(encoding="utf-8")
    title, _, rest = text.partition("\n")
    note = ("\n\n*This page is `BENCHMARKS.md` from the repository root, included when the manual is built; "
            "each figure there names the command that produced it.*\n")
    return title + note + rest


def pages(root: Path = ROOT) -> dict[str, str]:
    """Every generated page: path inside ``docs/`` -> Markdown text."""
    return {
        "reference/cli.md": cli_markdown(),
        "reference/http-api.md": openapi_markdown(openapi_schema()),
        "reference/settings.md": settings_markdown(),
        "benchmarks.md": benchmarks_markdown(root),
    }


def on_files(files, config):
    """MkDocs hook: add the generated pages to the site's files (they are never on disk)."""
    from mkdocs.structure.files import File

    for src_uri, text in pages(Path(config.config_file_path).parent).items():
        files.append(File.generated(config, src_uri, content=text))
    return files


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print("usage: reference.py OUT_DIR", file=sys.stderr)
        raise SystemExit(2)
    out = Path(sys.argv[1])
    for src_uri, text in pages().items():
        (out / src_uri).parent.mkdir(parents=True, exist_ok=True)
        (out / src_uri).write_text(text, encoding="utf-8")
