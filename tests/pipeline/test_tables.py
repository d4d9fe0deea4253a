"""Table I from a results list: paper row order, PS-min/PS-max and their C."""

from pipeline.tables import table1_csv, table1_markdown, table1_rows


def _result(placement, algorithm, C, auc_mean):
    return {"placement": list(placement), "algorithm": algorithm, "C": C, "auc_mean": auc_mean}


RESULTS = [
    # given out of the paper's order: (N-1, 0) first, then (0, 0); grid 5 so N-1 = 4
    _result((4, 0), "q", None, 10.0),
    _result((4, 0), "clear", 0.8, 12.0),
    _result((4, 0), "ps-0.1", 0.1, 3.0),
    _result((4, 0), "ps-pstar", 0.42, 20.0),
    _result((0, 0), "q", None, 5.0),
    _result((0, 0), "ps-0.9", 0.9, 7.5),
    _result((2, 2), "q", None, 1.0),
]


def test_rows_follow_the_paper_order_then_others():
    rows = table1_rows(RESULTS, grid=5)
    assert [r.placement for r in rows] == [(0, 0), (4, 0), (2, 2)]
    assert [r.label for r in rows] == ["(0, 0)", "(N-1, 0)", "(2, 2)"]


def test_ps_min_and_max_with_their_C():
    row = table1_rows(RESULTS, grid=5)[1]
    assert (row.clear, row.q) == (12.0, 10.0)
    assert (row.ps_min, row.ps_min_algorithm, row.ps_min_C) == (3.0, "ps-0.1", 0.1)
    assert (row.ps_max, row.ps_max_algorithm, row.ps_max_C) == (20.0, "ps-pstar", 0.42)


def test_one_ps_is_both_min_and_max_and_missing_columns_are_empty():
    rows = table1_rows(RESULTS, grid=5)
    assert rows[0].ps_min == rows[0].ps_max == 7.5 and rows[0].clear is None
    assert rows[2].ps_min is None


def test_markdown_and_csv_text():
    rows = table1_rows(RESULTS, grid=5)
    md = table1_markdown(rows).splitlines()
    assert md[0].startswith("| Distractor | (x, y) | CLEAR | Q | PS-min | C of PS-min | PS-max | C of PS-max |")
    assert md[3] == "| (N-1, 0) | (4, 0) | 12 | 10 | 3 | 0.1 | 20 | p* = 0.420 |"
    assert md[2] == "| (0, 0) | (0, 0) | — | 5 | 8 | 0.9 | 8 | 0.9 |"  # 7.5 rounds half to even
    csv = table1_csv(rows).splitlines()
    assert csv[0] == "distractor,x,y,CLEAR,Q,PS-min,PS-min algorithm,PS-min C,PS-max,PS-max algorithm,PS-max C"
    assert csv[2] == "\"(N-1, 0)\",4,0,12.0,10.0,3.0,ps-0.1,0.1,20.0,ps-pstar,0.42"
    assert csv[3] == "\"(2, 2)\",2,2,,1.0,,,,,,"
