"""Every op of ``torch.ops.procrustes``, one module each: schema, fake kernel, autograd
registration, reference kernel and sample inputs live together (extension-cpp's layout).

``OP_MODULES`` lists them; the generic tests (opcheck, gradients, reference parity) iterate it,
so a new op module added here is tested without further edits.
"""
from .. import _library
from . import gpa, gpa_implicit, gpa_step, kabsch, kabsch2d, special_procrustes, special_procrustes2d

OP_MODULES = (special_procrustes, special_procrustes2d, kabsch, kabsch2d, gpa_step, gpa, gpa_implicit)

_library.install_fallbacks()
