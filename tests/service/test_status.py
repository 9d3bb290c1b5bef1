"""Status rules: priorities and hysteresis."""

from bms_node.service.status import Status, StatusLogic


def update(logic, **kw):
    args = {"fault": False, "stale": False, "rejected_while_stale": False,
            "initialized": True, "soc_std": 0.1}
    args.update(kw)
    return logic.update(**args)


def test_priorities():
    logic = StatusLogic(0.02)
    assert update(logic, initialized=False) is Status.INITIALIZING
    assert update(logic, initialized=False, stale=True) is Status.INPUT_STALE
    assert update(logic, stale=True, rejected_while_stale=True) is Status.INPUT_INVALID
    assert update(logic, stale=True, fault=True) is Status.FAULT
    assert update(logic) is Status.CONVERGING
    assert update(logic, mismatch=True) is Status.MODEL_MISMATCH
    assert update(logic, mismatch=True, stale=True) is Status.INPUT_STALE
    assert update(logic, mismatch=True, initialized=False) is Status.INITIALIZING
    assert update(logic, conflict=True, mismatch=True, initialized=False) \
        is Status.INPUT_CONFLICT
    assert update(logic, conflict=True, stale=True) is Status.INPUT_STALE


def test_mismatch_ends_tracking_until_it_is_earned_again():
    logic = StatusLogic(0.02)
    got = [update(logic, soc_std=0.01, mismatch=m) for m in (False, True, False)]
    assert got == [Status.TRACKING, Status.MODEL_MISMATCH, Status.TRACKING]
    update(logic, soc_std=0.01, mismatch=True)
    assert update(logic, soc_std=0.03) is Status.CONVERGING  # 0.03 > 0.02: not re-earned


def test_tracking_with_hysteresis():
    logic = StatusLogic(0.02)
    seq = [0.05, 0.02, 0.03, 0.039, 0.041, 0.03, 0.019]
    got = [update(logic, soc_std=s) for s in seq]
    C, T = Status.CONVERGING, Status.TRACKING
    assert got == [C, T, T, T, C, C, T]


def test_status_values_are_the_dbc_enum():
    assert [s.value for s in Status] == list(range(9))


def test_auth_failure_outranks_everything_but_a_fault():
    logic = StatusLogic(0.02)
    logic.auth_failure = True
    assert update(logic, stale=True, conflict=True) == Status.AUTH_FAILURE
    assert update(logic, fault=True) == Status.FAULT
    logic.auth_failure = False
    assert update(logic, stale=True) == Status.INPUT_STALE
