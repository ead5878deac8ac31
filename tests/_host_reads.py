"""What the sync-free tests look for: the ATen ops that read a value on the host (a synchronisation on CUDA)."""

from torch.utils._python_dispatch import TorchDispatchMode

HOST_READS = frozenset({"_local_scalar_dense", "item", "is_nonzero", "nonzero", "masked_select"})


class OpNames(TorchDispatchMode):
    """Records the names of the ATen ops dispatched under it, in ``ops``."""

    def __init__(self):
        super().__init__()
        self.ops: set[str] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops.add(func.overloadpacket.__name__)
        return func(*args, **(kwargs or {}))
