"""recorder_node fuzzed over real DDS (issue 13, section 2): what ``fuzz_recorder.py`` sends
(NaN with several payloads, +-inf, 1e300, empty and 10^4-10^5-value arrays, odd stamps, names
and frame ids, bursts of up to 200 messages) interleaved with a valid stream, reliable, and
the bag compared with it: the recorder stays up and exits 0, ``soft-dosmc bag-info`` counts
every topic as sent, and our reader returns every message bit for bit, in order (wall clock)
or as the same multiset (``use_sim_time`` with bad clocks between the ticks: the receive times
follow that clock, so receive-time order is not the arrival order).
"""
from __future__ import annotations

import pytest

import fuzz_recorder as fr

SEED = 20261217
EXAMPLES = 40
FRAMES = 60


@pytest.mark.parametrize("sim_time", [False, True], ids=["wall_clock", "sim_time"])
def test_recorder_stores_fuzzed_messages_bit_for_bit(start_node, listener, tmp_path, sim_time):
    output = tmp_path / "bag"
    proc = start_node("recorder_node", name="recorder_node",
                      params=fr.recorder_params(output, sim_time))
    result = fr.recorder_campaign(listener, proc, output, EXAMPLES, SEED, FRAMES, sim_time)
    assert not result.problems, (result.problems, proc.tail())
    assert result.answered == result.frames == FRAMES
    topics = {key.split(":", 1)[0] for key in result.sent}
    classes = {key.split(":", 1)[1] for key in result.sent}
    assert set(fr.TOPICS) | ({"/clock"} if sim_time else set()) <= topics, result.sent
    assert {"values", "huge", "burst"} <= classes, result.sent
