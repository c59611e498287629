import pytest
import torch

from torch_gpis._validation import check_device
from torch_gpis.errors import InputDataError


def test_check_device_names_the_argument_and_returns_a_device():
    assert check_device("device", "cpu") == torch.device("cpu")
    with pytest.raises(InputDataError, match="`where` must be a torch device.*'nowhere'"):
        check_device("where", "nowhere")
    with pytest.raises(InputDataError, match="device type 'meta' is not supported"):
        check_device("device", "meta", types=("cpu", "cuda"))
    if not torch.cuda.is_available():
        with pytest.raises(InputDataError, match="`device` 'cuda:0' needs CUDA"):
            check_device("device", "cuda:0")
    else:
        n = torch.cuda.device_count()
        with pytest.raises(InputDataError, match=f"only {n} CUDA device"):
            check_device("device", f"cuda:{n}")
