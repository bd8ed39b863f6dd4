"""What an error reply of the service's API says, in one line, for its clients (the worker, `mhit sweep --api`)."""

from __future__ import annotations

import httpx


def error_detail(resp: httpx.Response) -> str | None:
    """The reason in a reply's JSON `detail`, one line: of FastAPI's validation list the first field (its
    `loc` without "body") and its message, of a text its first line; None when the reply gives none."""
    try:
        detail = resp.json().get("detail")
    except (ValueError, AttributeError):  # not JSON, or JSON that is not an object
        return None
    if isinstance(detail, list) and detail and isinstance(detail[0], dict):
        first = detail[0]
        loc = [str(p) for p in first.get("loc", []) if p != "body"]
        msg = str(first.get("msg", "invalid")).strip().splitlines()[0]
        more = f" (and {len(detail) - 1} more)" if len(detail) > 1 else ""
        return f"{'.'.join(loc) or 'body'}: {msg}{more}"
    if isinstance(detail, str) and detail.strip():
        return detail.strip().splitlines()[0]
    return None
