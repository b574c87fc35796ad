"""The device contract, checked: a driver class must satisfy its role's protocol, method by method.

``runtime_checkable`` protocols only look for attribute names; this also compares each method's
signature with the protocol's, so a driver whose ``grab`` forgot ``timeout`` (or renamed it) is refused
when its class is loaded (``registry.driver_class``), not in the middle of a run.
"""

from __future__ import annotations

import inspect
from typing import Any

from pydantic import BaseModel

from agent.drivers.base import ROLE_PROTOCOLS, Role


def protocol_methods(protocol: type) -> dict[str, inspect.Signature]:
    """The methods a protocol (and the protocols it extends) asks for, with their signatures."""
    out: dict[str, inspect.Signature] = {}
    for klass in reversed(protocol.__mro__):
        if not getattr(klass, "_is_protocol", False) or klass is object:
            continue
        for name, member in vars(klass).items():
            if not name.startswith("_") and inspect.isfunction(member):
                out[name] = inspect.signature(member)
    return out


def _params(sig: inspect.Signature) -> list[inspect.Parameter]:
    return [p for p in sig.parameters.values() if p.name != "self"]


def signature_problem(wanted: inspect.Signature, actual: inspect.Signature) -> str | None:
    """Why a driver's method cannot be called the way the engine calls the protocol's, or None."""
    have = {p.name: p for p in _params(actual)}
    takes_kwargs = any(p.kind is p.VAR_KEYWORD for p in have.values())
    positional = [p.name for p in _params(actual) if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    for i, p in enumerate(_params(wanted)):
        got = have.get(p.name)
        if got is None:
            if not takes_kwargs:
                return f"has no parameter {p.name!r}"
            continue
        if i >= len(positional) or positional[i] != p.name:
            return f"parameter {p.name!r} is not in position {i + 1}"
        if p.default is not p.empty and got.default is got.empty:
            return f"parameter {p.name!r} needs a default (callers may leave it out)"
    extra = [
        p.name
        for p in _params(actual)
        if p.name not in {q.name for q in _params(wanted)}
        and p.default is p.empty
        and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    ]
    if extra:
        return f"requires parameters the protocol does not pass: {', '.join(extra)}"
    return None


def contract_problems(cls: type) -> list[str]:
    """Everything that keeps a driver class from its role's contract (empty: it conforms)."""
    try:
        role = Role(getattr(cls, "role", None))
    except ValueError:
        return [f"role {getattr(cls, 'role', None)!r} is not one of {', '.join(Role)}"]
    problems = []
    options = getattr(cls, "Options", None)
    if not (isinstance(options, type) and issubclass(options, BaseModel)):
        problems.append("has no pydantic Options model")
    elif options.model_config.get("extra") != "forbid":
        problems.append("Options must refuse unknown keys (extra='forbid')")
    return problems + method_problems(cls, ROLE_PROTOCOLS[role], missing=f"missing (a {role} must have it)")


def method_problems(cls: type, protocol: type, missing: str = "missing") -> list[str]:
    """Each method of ``protocol`` that ``cls`` lacks (or leaves abstract) or cannot be called as asked."""
    problems = []
    for name, wanted in protocol_methods(protocol).items():
        member: Any = getattr(cls, name, None)
        if not callable(member) or getattr(member, "__isabstractmethod__", False):
            problems.append(f"{name}(): {missing}")
            continue
        why = signature_problem(wanted, inspect.signature(member))
        if why:
            problems.append(f"{name}(): {why}")
    return problems
