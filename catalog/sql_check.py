"""Is a SQL text one read-only statement? Judged by DuckDB's own parser, not by keywords.

:func:`read_only_problem` says why a statement is refused (None when it may run): it must
be exactly one statement of type SELECT (or an EXPLAIN of one), and its serialized query
tree may hold no writing node (DuckDB parses ``WITH x AS (DELETE ... RETURNING *) SELECT``
as a SELECT). :func:`planetcal.catalog.db.query` runs what passes on a sandboxed read-only
connection.
"""

from __future__ import annotations

import json
from typing import Any

import duckdb

# Query-tree nodes a read-only statement may contain (DuckDB's serialized SQL); anything
# else (a DELETE/INSERT/UPDATE inside a CTE, a node type added by a later DuckDB) is refused.
_READ_ONLY_NODES = frozenset(
    {"SELECT_NODE", "SET_OPERATION_NODE", "RECURSIVE_CTE_NODE", "CTE_NODE"}
)


def one_line(exc: BaseException) -> str:
    """A DuckDB error on one line (its caret lines under the SQL dropped)."""
    lines = [ln.strip() for ln in str(exc).splitlines()]
    keep = [ln for ln in lines if ln and not ln.startswith("LINE ") and set(ln) != {"^"}]
    return " ".join(keep)


def _node_types(tree: Any) -> set[str]:
    """Every ``type`` value ending in ``_NODE`` anywhere in a serialized statement."""
    out: set[str] = set()
    stack = [tree]
    while stack:
        item = stack.pop()
        if isinstance(item, dict):
            t = item.get("type")
            if isinstance(t, str) and t.endswith("_NODE"):
                out.add(t)
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
    return out


def _explained(sql: str) -> str:
    """The statement an ``EXPLAIN [ANALYZE] [(options)]`` statement explains, found with
    DuckDB's tokenizer (comments, the EXPLAIN and ANALYZE keywords and the option list
    skipped)."""
    tokens = [
        (off, kind) for off, kind in duckdb.tokenize(sql) if kind != duckdb.token_type.comment
    ]
    i = 1  # tokens[0] is EXPLAIN: the parser said the statement is one
    if i < len(tokens) and tokens[i][1] == duckdb.token_type.keyword:
        word = sql[tokens[i][0] : tokens[i + 1][0] if i + 1 < len(tokens) else len(sql)]
        if word.strip().lower() == "analyze":
            i += 1
    if i < len(tokens) and sql[tokens[i][0]] == "(":
        depth = 0
        while i < len(tokens):
            ch = sql[tokens[i][0]]
            depth += ch == "("
            depth -= ch == ")"
            i += 1
            if depth == 0:
                break
    if i >= len(tokens):
        return ""
    return sql[tokens[i][0] :]


def read_only_problem(
    con: duckdb.DuckDBPyConnection, sql: str, explained: bool = False
) -> str | None:
    """Why ``sql`` may not run on the read-only query path (None when it may): it must be
    exactly one SELECT (or an EXPLAIN of one) whose query tree holds only read-only nodes."""
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        return f"SQL does not parse: {one_line(exc)}"
    if len(statements) != 1:
        return f"give exactly one SQL statement (got {len(statements)})"
    kind = statements[0].type
    if kind == duckdb.StatementType.EXPLAIN and not explained:
        inner = _explained(sql)
        why = read_only_problem(con, inner, explained=True) if inner else "it explains nothing"
        return f"EXPLAIN is allowed of a SELECT only: {why}" if why else None
    if kind != duckdb.StatementType.SELECT:
        return (
            f"{kind.name} statements are refused: the query command is read-only "
            "(use SELECT; the catalog changes only through import and ingest)"
        )
    tree = json.loads(con.execute("SELECT json_serialize_sql(?)", [sql]).fetchall()[0][0])
    if tree.get("error"):
        return f"SQL cannot be checked: {tree.get('error_message', 'unknown error')}"
    bad = sorted(_node_types(tree) - _READ_ONLY_NODES)
    if bad:
        what = ", ".join(b.removesuffix("_NODE").removesuffix("_QUERY").lower() for b in bad)
        return (
            f"the statement writes ({what}, for example in a WITH clause): the query "
            "command is read-only"
        )
    return None
