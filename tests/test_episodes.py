from aifnav.episodes import EpisodeGate


def test_first_observation_may_announce_the_episode():
    g = EpisodeGate(0)
    assert g.on_obs(1) == "switched"  # obs of episode 1 before its episode message
    assert not g.on_episode(1)  # the late message does not clear the state again
    assert g.on_obs(0) == "stale"  # a late observation of the old episode
    assert g.on_obs(1) == "same"


def test_episode_message_switches_and_ids_may_go_back():
    g = EpisodeGate(None)
    assert g.on_obs(5) == "switched" and g.current == 5
    assert g.on_episode(3) and g.current == 3
    assert g.on_obs(5) == "stale"
    assert g.on_episode(5) and g.on_obs(5) == "same"  # an explicit message revives an id


def test_one_stray_observation_never_switches_a_confirming_gate():
    """Issue 23: an observation of an unseen episode is held; the current stream goes on."""
    g = EpisodeGate(0, confirm=3)
    assert g.on_obs(0, 40) == "same"
    assert g.on_obs(99, 500, "stray") == "held" and g.candidate == 99
    assert g.on_obs(0, 41) == "same" and g.current == 0 and g.candidate is None
    assert g.take_held() == []  # nothing to fold in: no switch happened
    # the run must be unbroken, of one episode, its steps never going back
    assert g.on_obs(99, 500) == "held" and g.on_obs(98, 501) == "held"  # another candidate
    assert g.on_obs(98, 400) == "held"  # steps went back: the run starts again
    assert g.on_obs(0, 42) == "same" and g.current == 0


def test_the_bridges_stream_switches_after_confirm_observations_and_hands_them_back():
    g = EpisodeGate(0, confirm=3)
    assert [g.on_obs(7, k, f"o{k}") for k in (0, 1)] == ["held", "held"]
    assert g.on_obs(7, 2, "o2") == "switched" and g.current == 7
    assert g.take_held() == ["o0", "o1"] and g.take_held() == []
    assert g.on_obs(7, 3) == "same"
    # a switch made by observations retires nothing: the stream of 0 going on brings it back
    assert 0 not in g.retired
    assert [g.on_obs(0, k) for k in (43, 44, 45)] == ["held", "held", "switched"]
    assert g.current == 0 and 7 not in g.retired
    # a repeat of one observation counts (a bridge re-announcing while its time stands still)
    assert [g.on_obs(7, 3, "r") for _ in range(3)] == ["held", "held", "switched"]
    assert g.take_held() == ["r", "r"]


def test_an_episode_message_switches_at_once_and_hands_back_what_came_first():
    g = EpisodeGate(0, confirm=3)
    assert g.on_obs(5, 0, "first") == "held"  # the new episode's first frame before its message
    assert g.on_episode(5) and g.current == 5 and 0 in g.retired
    assert g.take_held() == ["first"]
    assert g.on_obs(0, 41) == "stale"  # a late observation of the episode a message retired
    assert [g.on_obs(0, k) for k in (42, 43, 44)] == ["stale"] * 3  # for good
    assert g.on_obs(6, 0, "other") == "held" and g.on_episode(7)
    assert g.take_held() == []  # held for another episode: dropped
    assert not g.on_episode(7) and g.take_held() == []


def test_a_gate_that_just_started_follows_the_first_observation():
    g = EpisodeGate(None, confirm=3)
    assert g.on_obs(4, 10) == "switched" and g.current == 4 and not g.retired
    assert [g.on_obs(2, k) for k in (11, 12, 13)] == ["held", "held", "switched"]


def test_confirm_must_be_positive():
    import pytest

    with pytest.raises(ValueError, match="confirm must be at least 1, got 0"):
        EpisodeGate(0, confirm=0)
