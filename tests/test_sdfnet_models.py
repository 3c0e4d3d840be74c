"""The trainer's networks and losses (small tensors, CPU)."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from shapegen_data.sdfnet.losses import (  # noqa: E402
    occ_loss, occupancy_targets, sdf_loss, sketch_loss)
from shapegen_data.sdfnet.models import (  # noqa: E402
    CBatchNorm, ResNet18, SDFNet, ShapeEncoder, SketchEstimator)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def n_params(m):
    return sum(p.numel() for p in m.parameters())


def test_resnet18_is_torchvisions_layout():
    # torchvision.models.resnet18() has exactly this many parameters
    assert n_params(ResNet18()) == 11_689_512
    names = set(ResNet18().state_dict())
    assert {"conv1.weight", "bn1.running_mean", "layer4.1.conv2.weight",
            "layer2.0.downsample.0.weight", "fc.weight"} <= names


def test_shape_encoder_takes_the_input_channels_and_gives_a_256_code():
    enc = ShapeEncoder(in_channels=4)
    assert enc.features.conv1.weight.shape == (64, 4, 7, 7)
    assert enc(torch.randn(2, 4, 64, 64)).shape == (2, 256)
    with pytest.raises(RuntimeError):
        enc(torch.randn(2, 3, 64, 64))


def test_estimator_predicts_normalized_depth_unit_normals_and_silhouette():
    est = SketchEstimator().eval()
    out = est(3 * torch.randn(2, 3, 48, 48))
    assert out.shape == (2, 5, 48, 48)
    assert out[:, 0].min() >= 0 and out[:, 0].max() <= 1  # normalized depth (a sigmoid)
    norms = out[:, 1:4].norm(dim=1)
    assert torch.allclose(norms, torch.ones_like(norms), atol=1e-4)
    assert out[:, 4].min() < 0 < out[:, 4].max() or out[:, 4].abs().max() > 0  # a logit


def test_sdfnet_values_per_point_and_the_decoder_layout():
    net = SDFNet(in_channels=3)
    y = net(torch.randn(2, 3, 64, 64), torch.randn(2, 100, 3))
    assert y.shape == (2, 100)
    dec = net.decoder
    assert dec.fc_p.in_channels == 3 and dec.fc_p.out_channels == 256
    assert len(dec.blocks) == 5 and dec.fc_out.out_channels == 1


def test_cbn_starts_as_plain_batch_norm_and_is_driven_by_the_code():
    cbn = CBatchNorm(8, 16).train()
    x = torch.randn(3, 16, 50)
    plain = torch.nn.functional.batch_norm(x, None, None, training=True)
    assert torch.allclose(cbn(x, torch.randn(3, 8)), plain, atol=1e-5)
    torch.nn.init.normal_(cbn.conv_gamma.weight)
    c1, c2 = torch.randn(3, 8), torch.randn(3, 8)
    assert not torch.allclose(cbn(x, c1), cbn(x, c2))



def test_cbn_features_last_training_matches_batch_norm_then_the_code():
    """The folded train path (statistics into the code's scale and shift) gives what
    BatchNorm1d then scale and shift gives: values, gradients, running statistics."""
    torch.manual_seed(0)
    a, b = CBatchNorm(8, 16).train(), CBatchNorm(8, 16).train()
    for p in a.parameters():
        torch.nn.init.normal_(p)
    b.load_state_dict(a.state_dict())
    x = (3 * torch.randn(2, 40, 16) + 1).requires_grad_()
    c = torch.randn(2, 8, requires_grad=True)
    for _ in range(2):
        folded = a.forward_last(x, c)
        plain = b(x.transpose(1, 2), c).transpose(1, 2)  # the channels-first reference
        assert torch.allclose(folded, plain, atol=1e-5)
        g1 = torch.autograd.grad(folded.square().sum(), (x, c, *a.parameters()))
        g2 = torch.autograd.grad(plain.square().sum(), (x, c, *b.parameters()))
        for u, v in zip(g1, g2):
            assert torch.allclose(u, v, rtol=1e-4, atol=1e-4 * v.abs().max().item())
    assert int(a.bn.num_batches_tracked) == int(b.bn.num_batches_tracked) == 2
    assert torch.allclose(a.bn.running_mean, b.bn.running_mean, atol=1e-6)
    assert torch.allclose(a.bn.running_var, b.bn.running_var, rtol=1e-5)


def test_folded_batch_norm_backward_is_the_derivative():
    """The folded batch norm's closed-form backward against finite differences (float64),
    for the input and the code's per-item scale and shift."""
    from shapegen_data.sdfnet.models.sdfnet import _FoldedBatchNorm
    x = (3 * torch.randn(2, 7, 5, dtype=torch.float64) + 1).requires_grad_()
    gamma = torch.randn(2, 5, dtype=torch.float64, requires_grad=True)
    beta = torch.randn(2, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda x, g, b: _FoldedBatchNorm.apply(x, g, b, 1e-5)[0], (x, gamma, beta))

def test_decoder_output_depends_on_the_code():
    net = SDFNet(in_channels=3).eval()
    for p in net.decoder.parameters():  # move away from the identity initialisation
        torch.nn.init.normal_(p, std=0.1)
    pts = torch.randn(1, 20, 3)
    a = net.decoder(pts, torch.randn(1, 256))
    b = net.decoder(pts, torch.randn(1, 256))
    assert not torch.allclose(a, b)


def test_sdf_loss_weights_near_surface_points_by_four():
    sdf = torch.tensor([[0.005, -0.009, 0.2, -0.3]])
    pred = sdf + torch.tensor([[0.1, 0.1, 0.1, 0.1]])
    # two near-surface points (|sdf| < 0.01) count 4x: (4 + 4 + 1 + 1) * 0.1
    assert sdf_loss(pred, sdf).item() == pytest.approx(1.0, rel=1e-5)
    # summed over points, averaged over the batch
    assert sdf_loss(pred.repeat(3, 1), sdf.repeat(3, 1)).item() == pytest.approx(1.0, rel=1e-5)


def test_occupancy_is_inside_the_watertight_surface_and_bce():
    # Stored values are distances to the 0.003 offset surface: the original's sdf <= 0.003
    # is sdf <= 0 here.
    sdf = torch.tensor([[-0.1, -0.001, 0.0, 0.0001, 0.5]])
    assert occupancy_targets(sdf).tolist() == [[1.0, 1.0, 1.0, 0.0, 0.0]]
    confident = torch.tensor([[20.0, 20.0, 20.0, -20.0, -20.0]])
    assert occ_loss(confident, sdf).item() < 1e-6
    assert occ_loss(-confident, sdf).item() > 10


def test_sketch_loss_ignores_the_background():
    target = torch.zeros(1, 4, 8, 8)
    mask = torch.zeros(1, 1, 8, 8)
    mask[..., :4, :] = 1
    pred = torch.zeros(1, 4, 8, 8)
    pred[..., 4:, :] = 100.0  # wrong only off the silhouette
    assert sketch_loss(pred, target, mask).item() == 0.0
    pred[..., :4, :] = 2.0
    assert sketch_loss(pred, target, mask).item() == pytest.approx(4.0)
    # the silhouette channel adds its BCE over every pixel: 0 for a confident right answer
    logit = torch.where(mask > 0, torch.full_like(mask, 50.0), torch.full_like(mask, -50.0))
    right = torch.cat([torch.zeros(1, 4, 8, 8), logit], 1)
    assert sketch_loss(right, target, mask).item() == pytest.approx(0.0, abs=1e-6)
    wrong = torch.cat([torch.zeros(1, 4, 8, 8), -logit], 1)
    assert sketch_loss(wrong, target, mask).item() == pytest.approx(50.0, rel=1e-3)
