"""A frame must fit the sequence it joins: index and stamp move together."""
from gs_core.frames import MAX_PLAUSIBLE_FRAME_RATE_HZ, sequence_mismatch

KNOWN = {0: 10.0, 1: 10.1, 2: 10.2, 5: 10.5}


def test_frames_of_the_sequence_fit_it_wherever_they_fall():
    assert sequence_mismatch(6, 10.6, KNOWN) is None          # the next one
    assert sequence_mismatch(3, 10.3, KNOWN) is None          # tracked afterwards, in a gap
    assert sequence_mismatch(40, 14.0, KNOWN) is None         # after frames it missed
    assert sequence_mismatch(2, 10.2, KNOWN) is None          # a resend is the caller's business
    assert sequence_mismatch(0, 5.0, {}) is None              # nothing to fit yet


def test_a_copy_under_a_far_index_or_a_stamp_out_of_step_does_not_fit():
    assert "not on the same side" in sequence_mismatch(10**6, 10.2, KNOWN)    # frame 2 re-labelled
    assert "not on the same side" in sequence_mismatch(6, 10.4, KNOWN)        # later index, earlier stamp
    assert "not on the same side" in sequence_mismatch(3, 10.2, KNOWN)        # a stamp a known frame has
    far = int(MAX_PLAUSIBLE_FRAME_RATE_HZ * 1.0) + 10
    assert "frames from frame 5" in sequence_mismatch(5 + far, 11.5, KNOWN)   # too many frames in 1 s
    assert sequence_mismatch(5 + far - 20, 11.5, KNOWN) is None
