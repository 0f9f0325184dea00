"""Text and data put into the HTML pages the workflow writes (viewer, QC report).

Every string that comes from the user's files (photo names, sheet cells, paths, messages)
reaches a page through one of these functions, so a name such as
``x"><img src=x onerror=alert(1)><!--<script >`` shows as the text it is and never as markup:

- :func:`html_text` for element content and attribute values (``&``, ``<``, ``>``, quotes
  as character references);
- :func:`script_json` for data embedded as JSON in a ``<script>`` element: ``<``, ``>``
  and ``&`` as ``\\u003c``, ``\\u003e``, ``\\u0026`` (the same string for ``JSON.parse``; no
  ``</script``, ``<!--`` or ``<script`` inside, which would end or swallow the element);
- :func:`script_code` for the page's own JavaScript inlined in a ``<script>`` element.
"""

from __future__ import annotations

import html
import json

__all__ = ["html_text", "script_code", "script_json"]

_SCRIPT_JSON = str.maketrans({"<": "\\u003c", ">": "\\u003e", "&": "\\u0026",
                              "\u2028": "\\u2028", "\u2029": "\\u2029"})


def html_text(text) -> str:
    """``text`` (any value, as ``str``) safe as HTML element content or a quoted attribute value."""
    return html.escape(str(text), quote=True)


def script_json(obj) -> str:
    """``obj`` as compact JSON safe inside ``<script type="application/json">``: ``<``, ``>``
    and ``&`` are written as JSON escapes, so ``JSON.parse`` of the element's text gives
    ``obj`` back and the HTML parser sees no tag in it."""
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=False).translate(_SCRIPT_JSON)


def script_code(js: str) -> str:
    """JavaScript source safe to inline in ``<script>`` (no closing tag inside)."""
    return js.replace("</script", "<\\/script")
