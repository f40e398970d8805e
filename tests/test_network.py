import pytest
import torch

from dqnrobot.agent.network import QNetwork
from dqnrobot.errors import DqnRobotError


def test_output_shape_and_layer_sizes() -> None:
    net = QNetwork()
    x = torch.zeros(5, 2, 30, 50, dtype=torch.uint8)
    assert net(x).shape == (5, 4)
    # 30x50 -> conv 23x43 -> pool 11x21 -> conv 4x14 -> pool 2x7, 32 filters -> 448 features
    assert net.flat_features == 448
    assert net.features(x.float()).shape == (5, 448)
    # conv1 2*32*64+32, conv2 32*32*64+32, fc 448*256+256, out 256*4+4
    expected = (2 * 32 * 64 + 32) + (32 * 32 * 64 + 32) + (448 * 256 + 256) + (256 * 4 + 4)
    assert sum(p.numel() for p in net.parameters()) == expected == 185_668


def test_uint8_and_float_inputs_agree() -> None:
    torch.manual_seed(0)
    net = QNetwork()
    x = torch.randint(0, 256, (4, 2, 30, 50), dtype=torch.uint8)
    q_uint8 = net(x)
    q_float = net(x.float())
    torch.testing.assert_close(q_uint8, q_float, rtol=0, atol=0)
    # The 1/255 scaling is inside: a float input already in [0, 1] is a different (darker) image.
    assert not torch.allclose(net(x.float() / 255.0), q_uint8)


def test_different_inputs_give_different_q() -> None:
    torch.manual_seed(0)
    net = QNetwork()
    black = torch.zeros(1, 2, 30, 50, dtype=torch.uint8)
    white = torch.full((1, 2, 30, 50), 255, dtype=torch.uint8)
    assert (net(black) - net(white)).abs().max().item() > 1e-4


def test_other_sizes_and_bad_input() -> None:
    net = QNetwork(num_actions=3, in_frames=4, height=40, width=40)
    assert net(torch.zeros(2, 4, 40, 40)).shape == (2, 3)
    with pytest.raises(DqnRobotError, match="expects"):
        QNetwork()(torch.zeros(2, 30, 50))
    with pytest.raises(DqnRobotError, match="expects"):
        QNetwork()(torch.zeros(2, 2, 50, 30))
    with pytest.raises(DqnRobotError, match="too small"):
        QNetwork(height=10, width=50)
