"""core.arrays: the helpers the stages share."""

import hypothesis.extra.numpy as hnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from core.arrays import sorted_unique


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(np.int64, st.integers(0, 300), elements=st.integers(-(2**62), 2**62)), st.booleans())
def test_sorted_unique_is_numpys_unique(values, narrow):
    if narrow:
        values = values % 17  # many repeats
    got = sorted_unique(values)
    want = np.unique(values)
    assert got.dtype == want.dtype and np.array_equal(got, want)
    assert np.array_equal(sorted_unique(values.reshape(-1, 1)), want)  # flattened, as np.unique does
    assert np.array_equal(sorted_unique(values.astype(np.int32) if narrow else values), want.astype(got.dtype))
