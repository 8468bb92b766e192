"""cpu_groups: near-equal consecutive ranges that cover n exactly."""

from vtp_jax.ops import cpu_groups


def test_group_ranges_cover_n_in_at_most_n_ranges():
    assert cpu_groups.group_ranges(17, 9) == [(0, 1), (1, 3), (3, 5), (5, 7), (7, 9),
                                              (9, 11), (11, 13), (13, 15), (15, 17)]
    assert cpu_groups.group_ranges(3, 9) == [(0, 1), (1, 2), (2, 3)]  # at most n
    assert cpu_groups.group_ranges(5, 1) == cpu_groups.group_ranges(5, 0) == [(0, 5)]
    for n, g in ((216, 16), (20, 16), (64, 10)):
        ranges = cpu_groups.group_ranges(n, g)
        assert len(ranges) == min(g, n) and ranges[0][0] == 0 and ranges[-1][1] == n
        assert all(e == a2 and e - a in (n // g, n // g + 1)
                   for (a, e), (a2, _) in zip(ranges, ranges[1:] + [(n, n)]))
