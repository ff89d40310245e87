"""The pace keeper on processing times whose cost falls with the model range, as the node's does."""
from __future__ import annotations

import math

from occmae_core.pace import RANGES, PaceKeeper


def ms_at(model_range: float, slowdown: float = 1.0) -> float:
    """A cloud's time (ms) at a range: 60 ms at 20 m, 2 ms more per metre beyond, 130 ms at full range."""
    return slowdown * (130.0 if math.isinf(model_range) else 60.0 + 2.0 * max(model_range - 20.0, 0.0))


def run(keeper: PaceKeeper, clouds: int, period_ms: float = 100.0, slowdown: float = 1.0) -> list[float]:
    seen = []
    for _ in range(clouds):
        seen.append(keeper.model_range)
        keeper.update(ms_at(keeper.model_range, slowdown), period_ms)
    return seen


def test_it_widens_one_range_per_window_and_steps_back_after_two_clouds_over_the_budget():
    keeper = PaceKeeper(window=10)
    seen = run(keeper, 80)
    # 80 ms of a 100 ms period: 15 m (60), 20 m (60), 25 m (70), 30 m (80: fits), one window each; 40 m (100 ms)
    # is given up after its second cloud
    assert seen[:40] == [15.0] * 10 + [20.0] * 10 + [25.0] * 10 + [30.0] * 10
    assert seen[40:42] == [40.0, 40.0] and set(seen[42:]) == {30.0} and keeper.model_range == 30.0
    told = PaceKeeper(window=10)
    while told.model_range != 40.0:
        told.update(ms_at(told.model_range), 100.0)
    while told.model_range == 40.0:
        told.update(ms_at(40.0), 100.0)
    assert told.describe() == ("model range 40 -> 30 m: the second slowest of the last clouds took 100 ms at "
                                   "40 m, budget 80 ms")


def test_a_range_that_missed_is_tried_again_after_the_retry_or_when_the_budget_grows():
    keeper = PaceKeeper(window=10, retry=100)
    seen = run(keeper, 170)
    # 40 m missed at cloud 42: not tried again until cloud 142, then for two clouds, and back
    assert set(seen[42:142]) == {30.0} and seen[142:144] == [40.0, 40.0] and set(seen[144:]) == {30.0}
    run(keeper, 15, period_ms=130.0)  # a slower sensor: a budget of 104 ms, which 40 m fits
    assert keeper.model_range == 40.0


def test_a_period_that_jitters_does_not_count_as_a_grown_budget():
    keeper = PaceKeeper(window=10, retry=600)
    seen = []
    for k in range(400):  # a sensor near 10 Hz as the node measures it: 100.6-101.4 ms
        seen.append(keeper.model_range)
        keeper.update(ms_at(keeper.model_range), 101.0 + 0.4 * math.sin(k))
    assert seen.count(40.0) == 2 and set(seen[60:]) == {30.0}  # 40 m is given up once and not retried
    # the sensor at 9 Hz: a budget 10 % larger (89 ms) tries 40 m again at once (100 ms: given up again)
    assert run(keeper, 4, period_ms=111.0) == [30.0, 40.0, 40.0, 30.0]


def test_it_widens_to_full_range_when_the_machine_gets_faster():
    keeper = PaceKeeper(window=10, retry=50)
    run(keeper, 60, slowdown=1.0)
    assert keeper.model_range == 30.0
    run(keeper, 200, slowdown=0.5)  # twice as fast: everything fits, every voxel again
    assert keeper.model_range == math.inf


def test_the_user_range_is_the_farthest_and_the_nearest_step_the_floor():
    keeper = PaceKeeper(farthest=35.0, window=5)
    assert keeper.ranges == [35.0, 30.0, 25.0, 20.0, 15.0] and keeper.model_range == RANGES[-1] == 15.0
    run(keeper, 100, slowdown=3.0)  # nothing fits: it rests at the nearest range
    assert keeper.model_range == 15.0
    run(keeper, 100, slowdown=0.1)
    assert keeper.model_range == 35.0  # never beyond the user's range
    idle = PaceKeeper(window=5)
    for _ in range(20):
        idle.update(1.0, 0.0)  # no input period known yet: no decision
    assert idle.model_range == 15.0


def test_one_late_cloud_does_not_step_it_back_two_do():
    keeper = PaceKeeper(window=10)
    run(keeper, 50)  # 40 m given up at cloud 42
    assert keeper.model_range == 30.0
    keeper.update(300.0, 100.0)  # a hiccup (the driver, a page fault)
    assert keeper.model_range == 30.0
    keeper.update(ms_at(30.0), 100.0)
    keeper.update(300.0, 100.0)  # a second late cloud within the window
    assert keeper.model_range == 25.0


def test_its_news_tells_where_it_settles_not_the_probes_it_gives_up():
    keeper = PaceKeeper(window=10, retry=100)
    news = []
    for _ in range(200):  # climbs to 30 m, gives 40 m up at cloud 42 and again at 142
        keeper.update(ms_at(keeper.model_range), 100.0)
        news.append(keeper.news())
    told = [(k, n) for k, n in enumerate(news) if n]
    assert [k for k, _ in told] == [51]  # once: 30 m held ten clouds after 40 m was given up
    assert told[0][1] == ("model range 30 m for 10 clouds; the last step: model range 40 -> 30 m: the second "
                          "slowest of the last clouds took 100 ms at 40 m, budget 80 ms")
    for _ in range(40):  # a slower sensor: 40 m fits its 104 ms budget, 50 m (120 ms) is tried and given up
        keeper.update(ms_at(keeper.model_range), 130.0)
        news.append(keeper.news())
    assert [n for n in news[200:] if n] == [
        "model range 40 m for 10 clouds (told before: 30 m); the last step: model range 50 -> 40 m: the second "
        "slowest of the last clouds took 120 ms at 50 m, budget 104 ms"]
