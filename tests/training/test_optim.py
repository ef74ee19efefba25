"""The optimiser the config builds: fused Adam by default, the same updates as the plain loop."""

import torch

from atlas.plugins.testing import build_model, tiny_batch, tiny_scene


def test_fused_adam_is_the_default_and_updates_as_the_plain_loop(tmp_path):
    """Five steps of real gradients (autograd gives each parameter's gradient that parameter's layout, which
    the fused kernel needs: the decoder's channels-last weights included) with fused and with plain Adam."""
    scene = tiny_scene(tmp_path)
    fused_model = build_model(["decoder.channels_last=true"], seed=1).train()
    plain_model = build_model(["decoder.channels_last=true", "optim.fused=false"], seed=1).train()
    fused, plain = fused_model.configure_optimizers(), plain_model.configure_optimizers()
    assert isinstance(fused, torch.optim.Adam) and fused.defaults["fused"] is True and not plain.defaults["fused"]
    start = [p.detach().clone() for p in fused_model.parameters()]
    batch = tiny_batch(fused_model, scene, num_frames=4)
    for _ in range(5):
        for model, opt in ((fused_model, fused), (plain_model, plain)):
            opt.zero_grad(set_to_none=True)
            outputs, context = model(batch)
            torch.stack([v.float() for v in model.losses(outputs, batch, context).values()]).sum().backward()
            opt.step()
        with torch.no_grad():  # follow the plain run, so that only one step's rounding is compared each time
            for a, b in zip(fused_model.parameters(), plain_model.parameters()):
                torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
                a.copy_(b)
    assert any(not torch.equal(a, b) for a, b in zip(start, plain_model.parameters()))  # it trained
