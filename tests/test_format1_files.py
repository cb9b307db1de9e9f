"""Files written before trainable premises (format 1: widths a buffer, no log_widths) still load, and the
learner resumed from one takes the same steps as the library that wrote it (issue 12, deliverable 1).

tests/data/format1_checkpoint.pt: ``save_checkpoint`` of a G-FNN and its learner after 120 samples of
spec §4.1's data, written by afnc-torch at commit f4ae12d; format1_continued.pt: that library's network
after resuming the file and observing the remaining 79 samples."""

from pathlib import Path

import torch

from afnc_torch.checkpoints import resume
from afnc_torch.offline.datasets import dsi_reference

DATA = Path(__file__).resolve().parent / "data"


def test_a_format_1_checkpoint_resumes_and_continues_as_before():
    payload = torch.load(DATA / "format1_checkpoint.pt", weights_only=True)
    assert "log_widths" not in payload["model"]
    net, lrn, meta = resume(DATA / "format1_checkpoint.pt")
    assert torch.equal(net.widths, payload["model"]["widths"])
    assert torch.equal(net.log_widths.detach(), payload["model"]["widths"].log())
    d = dsi_reference()
    for x, t in zip(d.x_train[120:], d.t_train[120:]):
        lrn.observe(x, t)
    want = torch.load(DATA / "format1_continued.pt", weights_only=True)
    for name in ("centers", "widths", "weight", "input_offset", "input_scale"):
        got = getattr(net, name).detach()
        assert got.shape == want[name].shape, name
        torch.testing.assert_close(got, want[name], rtol=1e-9, atol=1e-12)
