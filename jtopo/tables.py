"""Plain-text tables: the one layout every printed table of jtopo and its scripts uses.

>>> print(format_table(["method", "t %"], [["VONet", "1.25"], ["ORB", "12.50"]], align="<>",
...                    rule=True))
method    t %
------  -----
VONet    1.25
ORB     12.50
"""

from __future__ import annotations

from typing import Sequence


def format_table(header: Sequence, rows: Sequence[Sequence], *, align: str = "<",
                 sep: str = "  ", rule: bool = False, min_widths: Sequence[int] = (),
                 title: str = "") -> str:
  """`rows` of cells (each written with `str`) under `header`, in aligned columns.

  `align` holds one of `<` (left) or `>` (right) per column, or a single one for all columns.
  Each column is as wide as its widest cell, or `min_widths[i]` when that is wider. `rule` puts
  a line of dashes under the header; `title`, when given, is the first line. Lines carry no
  trailing spaces.
  """
  cells = [[str(c) for c in header]] + [[str(c) for c in r] for r in rows]
  n = len(header)
  aligns = align * n if len(align) == 1 else align
  if len(aligns) != n or any(len(r) != n for r in cells):
    raise ValueError(f"every row and `align` need {n} columns")
  widths = [max([len(r[i]) for r in cells] + list(min_widths[i:i + 1])) for i in range(n)]
  if rule:
    cells.insert(1, ["-" * w for w in widths])
  lines = [title] if title else []
  lines += [sep.join(f"{c:{a}{w}}" for c, a, w in zip(r, aligns, widths)).rstrip()
            for r in cells]
  return "\n".join(lines)
