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
