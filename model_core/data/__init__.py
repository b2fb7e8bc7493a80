"""Data: the synthetic data builders and the readers of real point-cloud formats (docs/data.md)."""

import warnings

# numpy's text parser warns about input without rows ("loadtxt: input contained no data") and about blank lines
# within max_rows ("Input line 7 contained no data"); the readers count the rows they get themselves, and a
# filter set once here is safe in the service's decoding threads (warnings.catch_warnings is not)
warnings.filterwarnings("ignore", message=r"(loadtxt: input|Input line \d+) contained no data", category=UserWarning)
# numpy reads a .npy header as a Python literal: a damaged one with a backslash in a string makes the compiler warn
# "invalid escape sequence" (DeprecationWarning, SyntaxWarning from 3.12) before read_npy refuses the header
for _category in (DeprecationWarning, SyntaxWarning):
    warnings.filterwarnings("ignore", message=r"invalid escape sequence", category=_category)
