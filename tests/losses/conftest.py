import pytest
import torch


@pytest.fixture(scope="module")
def one_thread():
    """Run a test module on one intra-op thread.

    Tensors this small gain nothing from threads, and on a shared, busy CPU the threads of one
    op wait for each other (tens of times slower). Opt in with
    `pytestmark = pytest.mark.usefixtures("one_thread")`.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
