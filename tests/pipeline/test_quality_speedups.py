"""pipeline.quality's faster paths give what the plain ones give: the median by one int64 key sort
(whole milliseconds) against np.lexsort's, and the reasons by bit pattern against a loop per flag."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.quality import FLAGS, ROLE_CODES, QualityTable, _median_by_group, participant_columns, quality_flags
from pipeline.study import QualityRules


def plain_median(group: np.ndarray, values: np.ndarray, n_groups: int) -> np.ndarray:
    out = np.full(n_groups, np.nan)
    for g in range(n_groups):
        if (group == g).any():
            out[g] = np.median(values[group == g])
    return out


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 6), st.integers(0, 2**31 - 1) | st.integers(0, 3000)), max_size=60),
       st.booleans())
def test_median_by_group_equals_numpys_median_for_whole_and_fractional_ms(pairs, fractional):
    group = np.array([g for g, _ in pairs], dtype=np.int64)
    values = np.array([v for _, v in pairs], dtype=float) + (0.25 if fractional else 0.0)
    np.testing.assert_array_equal(_median_by_group(group, values, 7), plain_median(group, values, 7))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.lists(st.tuples(st.sampled_from([1, -1, 0]), st.integers(0, 1000)), min_size=4, max_size=4),
                min_size=1, max_size=12),
       st.sets(st.sampled_from(FLAGS)))
def test_reasons_are_the_raised_excluding_flags_in_flags_order(answers, exclude):
    n = len(answers)
    roles = np.array([ROLE_CODES["main"]] * 3 + [ROLE_CODES["catch"]], dtype=np.int64)
    table = QualityTable(
        participant=np.repeat(np.arange(n), 4), action=np.tile(np.arange(4), n),
        label=np.array([lab for row in answers for lab, _ in row], dtype=np.int64),
        response_ms=np.array([ms for row in answers for _, ms in row], dtype=float),
        action_role=roles, action_expected=np.array([1, 1, -1, 1]),
        comprehension_attempts=np.ones(n, dtype=np.int64), comprehension_passed=np.arange(n) % 2 == 0,
        time_on_task_s=np.full(n, 30.0))
    report = quality_flags(table, QualityRules(exclude=tuple(exclude), min_others=1))
    for i in range(n):
        assert report.reasons[i] == [name for name in FLAGS if name in exclude and report.flags[name][i]]
    picked = participant_columns(report, [n - 1, 0])
    assert picked == [participant_columns(report)[n - 1], participant_columns(report)[0]]
