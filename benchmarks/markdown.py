"""Markdown of the benchmark reports (``tables.md`` of both harnesses): a table, and titled sections after an intro."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub-flavoured markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def markdown_document(intro: Sequence[str], sections: Sequence[tuple[str, str]]) -> str:
    """The ``intro`` lines, then a ``## title`` section per ``(title, text)``; blank lines between, a final newline."""
    body = [f"## {title}\n\n{text}" for title, text in sections]
    return "\n".join(intro) + "\n\n" + "\n\n".join(body) + "\n"
