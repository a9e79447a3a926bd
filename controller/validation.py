"""One way to turn a pydantic ValidationError into (dotted field, message), for every config
and manifest error the service reports: the first problem, and how many more there are."""

from __future__ import annotations

from pydantic import ValidationError


def first_error(e: ValidationError) -> tuple[str, str]:
    errors = e.errors()
    err = errors[0]
    field = ".".join(str(p) for p in err["loc"]) or "(root)"
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return field, f"{err['msg']}{more}"
