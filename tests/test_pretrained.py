"""A torchvision-layout ResNet state dict loads into the encoder and reproduces torch's features."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_tiny_cfg

from ctjax.models import adapter, pretrained
from ctjax.training import stage2 as train

torch = pytest.importorskip("torch")
nnt = torch.nn


class BasicBlock(nnt.Module):  # torchvision.models.resnet.BasicBlock, same parameter names
    def __init__(self, c_in, c_out, stride):
        super().__init__()
        self.conv1 = nnt.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nnt.BatchNorm2d(c_out)
        self.conv2 = nnt.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nnt.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nnt.Sequential(nnt.Conv2d(c_in, c_out, 1, stride, bias=False), nnt.BatchNorm2d(c_out))

    def forward(self, x):
        h = torch.relu(self.bn1(self.conv1(x)))
        h = self.bn2(self.conv2(h))
        return torch.relu((x if self.downsample is None else self.downsample(x)) + h)


class TinyResNet(nnt.Module):
    def __init__(self):
        super().__init__()
        self.conv1 = nnt.Conv2d(3, 8, 7, 2, 3, bias=False)
        self.bn1 = nnt.BatchNorm2d(8)
        self.layer1 = nnt.Sequential(BasicBlock(8, 8, 1))
        self.layer2 = nnt.Sequential(BasicBlock(8, 16, 2))
        self.fc = nnt.Linear(16, 10)

    def forward(self, x):
        x = torch.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(x)
        return f1, self.layer2(f1)


def _cfg(path=""):
    return make_tiny_cfg(**{"adapter.norm": "frozen_bn", "adapter.stem_kernel": 7, "adapter.padding": "torch",
                            "adapter.pretrained": path})


def _torch_model():
    torch.manual_seed(0)
    m = TinyResNet()
    for mod in m.modules():  # non-trivial BatchNorm statistics, so the folding is exercised
        if isinstance(mod, nnt.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.2, 0.2)
    return m.eval()


@pytest.mark.slow
def test_loaded_encoder_matches_torch_features(tmp_path):
    from safetensors.torch import save_file

    m = _torch_model()
    path = tmp_path / "resnet.safetensors"
    save_file({k: v.contiguous() for k, v in m.state_dict().items()}, str(path))
    cfg = _cfg(str(path))
    params = train.init_state(cfg, jax.random.key(0)).params  # loads adapter.pretrained
    x = np.random.default_rng(0).uniform(0, 1, (32, 32, 3)).astype(np.float32)
    z = adapter.robot_embedding(params, adapter.arch(cfg.adapter, cfg.data), 0)
    feats = adapter.encode(params, adapter.arch(cfg.adapter, cfg.data), jnp.asarray(x), z, film=False)
    with torch.no_grad():
        f1, f2 = m(torch.from_numpy(x.transpose(2, 0, 1)[None].copy()))
    np.testing.assert_allclose(feats[0], f1[0].numpy().transpose(1, 2, 0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(feats[1], f2[0].numpy().transpose(1, 2, 0), rtol=1e-4, atol=1e-4)


def test_pt_file_is_read_with_weights_only(tmp_path):
    m = _torch_model()
    path = tmp_path / "resnet.pt"
    torch.save(m.state_dict(), path)
    sd = pretrained.load_state_dict(path)
    assert set(sd) == set(m.state_dict()) and np.allclose(sd["conv1.weight"], m.conv1.weight.detach().numpy())


def test_bad_state_dicts_name_the_key():
    cfg = _cfg()
    params = adapter.init(jax.random.key(0), adapter.arch(cfg.adapter, cfg.data))
    sd = {k: v.numpy() for k, v in _torch_model().state_dict().items()}
    broken = dict(sd)
    del broken["layer2.0.bn1.running_var"]
    with pytest.raises(ValueError, match="layer2.0.bn1.running_var"):
        pretrained.load_into(params, cfg.adapter, broken)
    wrong = dict(sd)
    wrong["layer1.0.conv1.weight"] = np.zeros((8, 8, 5, 5), np.float32)
    with pytest.raises(ValueError, match="layer1.0.conv1.weight"):
        pretrained.load_into(params, cfg.adapter, wrong)
    with pytest.raises(ValueError, match="frozen_bn"):
        pretrained.load_into(params, make_tiny_cfg().adapter, sd)
