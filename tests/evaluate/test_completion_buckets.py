"""The input-size buckets of the completion evaluation: half-open ranges of the issue's '< 50, 50-300, 300-1000,
> 1000'."""

import pytest

from model_core.evaluate.completion import bucket_of


@pytest.mark.parametrize(("n", "bucket"), [(1, "<50"), (49, "<50"), (50, "50-300"), (299, "50-300"),
                                           (300, "300-1000"), (999, "300-1000"), (1000, ">1000"), (10**6, ">1000")])
def test_every_size_has_one_bucket(n, bucket):
    assert bucket_of(n) == bucket


@pytest.mark.parametrize("n", [0, -3])
def test_an_empty_input_has_no_bucket(n):
    with pytest.raises(ValueError, match="number of input points"):  # was StopIteration
        bucket_of(n)
