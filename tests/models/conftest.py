import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    # These networks are tiny: they gain nothing from intra-op threads, and on a shared, busy CPU
    # the threads of one op wait for each other (tens of times slower).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
