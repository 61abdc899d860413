"""Print a new number in the style of the literal it replaces.

The backend changes only the digits of a literal, so a PolyScope waypoint ``.208562815508``
stays a leading-dot float with 12 decimals, ``0.000000`` keeps its 6 decimals, ``1.0E-10``
stays in upper-case exponent form, and an integer slot (``gain=300``) never becomes ``300.0``.

Styles, decided from the old literal without its sign:

* integer slot (``is_int``): the value rounded to the nearest integer;
* exponent form (``1e-6``, ``2.2262468560063465E-5``): normalized mantissa with the shortest
  digits that give the value back, but at least as many mantissa decimals as the old one; the
  exponent letter, an explicit ``+`` and zero padding of the exponent are kept;
* fixed decimals: a leading-dot float (``.2085``, PolyScope prints a fixed count of decimals)
  or a fraction ending in ``0`` with two or more decimals (``0.000000``, ``0.250``): the value
  rounded to the same number of decimals, the leading zero dropped again for ``|v| < 1``;
* plain float (``1.3962634015954636``, ``0.25``, ``1.0``, ``1.``): the shortest positional
  text that gives the value back exactly, with at least one decimal (``2.0``, never ``2``);
* an integer literal in a float slot (``a=1``): an integer if the value is integral, else a
  plain float.

A ``+`` on the old literal is kept for non-negative values; negative values get ``-``.
"""
from __future__ import annotations

import math
import re
from decimal import Decimal

_EXPONENT = re.compile(r"^(?P<int>\d*)(?:\.(?P<frac>\d*))?(?P<e>[eE])(?P<esign>[-+]?)(?P<edigits>\d+)$")
_DECIMAL = re.compile(r"^(?P<int>\d*)\.(?P<frac>\d*)$")
_INTEGER = re.compile(r"^\d+$")


def format_like(old_text: str, value: float | int, is_int: bool) -> str:
    """The text of ``value`` written in the style of the literal ``old_text``.

    Raises ``ValueError`` for a value that no literal can hold (NaN, infinity) or for an
    ``old_text`` that is not a numeric literal.
    """
    if not math.isfinite(value):
        raise ValueError(f"cannot write {value!r} as a numeric literal")
    sign, body = _split_sign(old_text)
    if is_int:
        number = int(round(value))
        return _with_sign(sign, number < 0, str(abs(number)))
    negative = value < 0
    magnitude = abs(float(value))
    if match := _EXPONENT.match(body):
        return _with_sign(sign, negative, _exponent_form(magnitude, match))
    if (match := _DECIMAL.match(body)) and (match["int"] or match["frac"]):
        return _with_sign(sign, negative, _decimal_form(magnitude, match))
    if _INTEGER.match(body):
        text = str(int(magnitude)) if magnitude.is_integer() else _shortest_positional(magnitude)
        return _with_sign(sign, negative, text)
    raise ValueError(f"not a numeric literal: {old_text!r}")


def _split_sign(text: str) -> tuple[str, str]:
    text = text.strip()
    if text[:1] in "+-" and text:
        return text[0], text[1:].lstrip()
    return "", text


def _with_sign(old_sign: str, negative: bool, digits: str) -> str:
    if negative and float(digits) != 0:  # no "-0.000" when the value rounds to zero
        return "-" + digits
    return ("+" if old_sign == "+" else "") + digits


def _decimal_form(magnitude: float, match: re.Match[str]) -> str:
    int_part, frac = match["int"], match["frac"]
    fixed = int_part == "" or (len(frac) >= 2 and frac.endswith("0"))
    if fixed:
        text = f"{magnitude:.{len(frac)}f}"
        if int_part == "" and text.startswith("0."):
            text = text[1:]
        return text
    text = _shortest_positional(magnitude)
    if frac == "" and magnitude.is_integer():
        return text.split(".")[0] + "."  # keep the trailing-dot style ``1.``
    return text


def _shortest_positional(magnitude: float) -> str:
    """Shortest round-tripping digits in positional notation, with at least one decimal."""
    text = format(Decimal(repr(magnitude)), "f")
    return text if "." in text else text + ".0"


def _exponent_form(magnitude: float, match: re.Match[str]) -> str:
    frac_digits = len(match["frac"] or "")
    if magnitude == 0:
        digits, exponent = "0", 0
    else:
        _, digit_tuple, exp = Decimal(repr(magnitude)).normalize().as_tuple()
        digits = "".join(map(str, digit_tuple))
        exponent = exp + len(digits) - 1
    head, tail = digits[0], digits[1:].rstrip("0")
    tail = tail.ljust(frac_digits, "0")
    mantissa = head + ("." + tail if tail else ("." if match["frac"] == "" else ""))
    esign = "-" if exponent < 0 else ("+" if match["esign"] == "+" else "")
    width = len(match["edigits"]) if match["edigits"].startswith("0") else 1  # keep ``E-05`` padding
    edigits = str(abs(exponent)).rjust(width, "0")
    return f"{mantissa}{match['e']}{esign}{edigits}"
