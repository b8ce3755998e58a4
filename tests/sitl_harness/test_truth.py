import pytest

from sitl_harness.truth import TruthPose, truth_key


def test_round_trip():
    pose = TruthPose("3", 1.5, 2.0, -1.0, 1.5, 0.3, 0.1, -0.2, True)
    assert TruthPose.decode(pose.encode()) == pose
    assert truth_key("demo", "3") == "swarmlink/demo/truth/3"


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"{}",
        b"[1,2]",
        b'{"node":"1","t_s":NaN,"north_m":0,"east_m":0,"height_m":0,"yaw_rad":0}',
        b"\xff\xfe",
    ],
)
def test_garbage_refused(payload):
    with pytest.raises(ValueError):
        TruthPose.decode(payload)


def test_the_simulator_and_the_recorder_share_one_type():
    import companion.truth
    from companion.bringup import record

    assert TruthPose is companion.truth.TruthPose
    assert record.TruthPose is TruthPose
