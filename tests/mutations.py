"""A hypothesis strategy of damaged copies of a valid input, shared by the readers' and the service's tests."""

from __future__ import annotations

from hypothesis import strategies as st

from bench.fuzz import TOKENS


@st.composite
def mutated(draw, data: bytes) -> bytes:
    """``data`` with one to six changes: a byte, an inserted token (bench.fuzz.TOKENS), a deletion, a cut or a
    copied chunk; half of them in the first 128 bytes, where the headers are."""
    b = bytearray(data)
    for _ in range(draw(st.integers(1, 6))):
        head = draw(st.booleans())
        i = draw(st.integers(0, max(min(len(b), 128 if head else len(b)) - 1, 0)))
        op = draw(st.sampled_from(["byte", "insert", "delete", "truncate", "copy"]))
        if op == "byte" and b:
            b[i] = draw(st.integers(0, 255))
        elif op == "insert":
            b[i:i] = draw(st.sampled_from(TOKENS))
        elif op == "delete":
            del b[i:i + draw(st.integers(1, 20))]
        elif op == "truncate":
            del b[i:]
        elif op == "copy":
            j = draw(st.integers(0, max(len(b) - 1, 0)))
            b[j:j] = b[i:i + draw(st.integers(1, 60))]
    return bytes(b)
