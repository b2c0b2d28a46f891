"""Device cleanliness of the torch modules: no host synchronisation, host-to-device copy or numpy call inside
forward and backward; torch.func transforms; CUDA (skipped without a GPU)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import procedural_meshes

from nric.nn import IntegrabilityModule, NRICDecoder, NRICMap, NRICShape, ShellEnergyModule, admissible_lengths

CUDA = torch.cuda.is_available()


def _mesh():
    V, F = procedural_meshes()["rolled_grid"]
    return np.asarray(V, float), F


def _pipelines(V, F, device, dtype):
    """``name -> (callable, input)`` for every sync-free module, built (and their caches warmed) on ``device``."""
    nmap = NRICMap(F)
    Vt = torch.tensor(V, dtype=dtype, device=device)
    z = nmap(Vt).detach()
    z_def = (z * 1.01).detach()
    energy = ShellEnergyModule(F, bending_weight=0.1)
    integ = IntegrabilityModule(F)
    decoder = NRICDecoder(F, reference=V, method="frames").to(device=device, dtype=dtype)
    shape = NRICShape(V, F).to(device=device, dtype=dtype)
    return {
        "map": (nmap, Vt),
        "energy": (lambda zd: energy(z, zd), z_def),
        "integrability": (integ, z_def),
        "decoder_frames": (decoder, z_def),
        "shape_forward": (lambda _: shape(), None),
        "shape_integrability": (lambda _: shape.integrability(), None),
    }, shape


def _run(fn, x, shape):
    """Forward, backward and double backward (create_graph) of one pipeline; returns the output."""
    if x is None:
        params = list(shape.parameters())
        out = fn(None)
        # allow_unused: the integrability residual does not depend on the rigid placement's parameters.
        grads = torch.autograd.grad(out.pow(2).sum(), params, create_graph=True, allow_unused=True)
        torch.autograd.grad(sum(g.sum() for g in grads if g is not None), params, allow_unused=True)
        return out
    x = x.clone().requires_grad_()
    out = fn(x)
    (g,) = torch.autograd.grad(out.pow(2).sum(), x, create_graph=True)
    torch.autograd.grad(g.sum(), x)
    return out


class _Forbidden:
    """Replaces host-side tensor constructors while active: a call means a per-call copy or numpy round trip."""

    NAMES = ("tensor", "as_tensor", "from_numpy")

    def __enter__(self):
        self.saved = {n: getattr(torch, n) for n in self.NAMES}
        self.saved_numpy = torch.Tensor.numpy
        for n in self.NAMES:
            setattr(torch, n, self._fail(n, self.saved[n]))
        torch.Tensor.numpy = self._fail("Tensor.numpy", None)
        return self

    @staticmethod
    def _fail(name, original):
        def fail(*args, **kwargs):
            if name == "as_tensor" and args and isinstance(args[0], torch.Tensor):
                return original(*args, **kwargs)  # a tensor already: a dtype/device cast on the device, no copy
            raise AssertionError(f"torch.{name} called inside a forward or backward pass")
        return fail

    def __exit__(self, *exc):
        for n, f in self.saved.items():
            setattr(torch, n, f)
        torch.Tensor.numpy = self.saved_numpy
        return False


def test_forward_and_backward_on_the_meta_device():
    """Meta tensors carry no data: any host synchronisation (``bool``, ``item``, ``nonzero``, ``.cpu()``) raises, and
    with the tensor constructors disabled so does any per-call host-to-device copy or numpy call."""
    V, F = _mesh()
    pipelines, shape = _pipelines(V, F, "meta", torch.float64)
    for fn, x in pipelines.values():
        _run(fn, x, shape)  # warm the per-device index caches
    with _Forbidden():
        for name, (fn, x) in pipelines.items():
            out = _run(fn, x, shape)
            assert out.device.type == "meta", name


def test_energy_check_is_asynchronous_off_the_cpu():
    V, F = _mesh()
    z = NRICMap(F)(torch.tensor(V, device="meta"))
    value = ShellEnergyModule(F, reference=V)(z, z * 1.01)  # check=True: a device-side assertion, no host synchronisation
    assert value.device.type == "meta"


def test_torch_func_transforms():
    V, F = _mesh()
    # The energy's admissibility check is skipped inside the transforms.
    nmap, energy, integ = NRICMap(F), ShellEnergyModule(F, reference=V), IntegrabilityModule(F)
    decoder = NRICDecoder(F, reference=V, method="frames")
    Vt = torch.from_numpy(V)
    Vb = torch.stack([Vt, 1.1 * Vt, Vt + 0.01])
    z0 = nmap(Vt)
    fns = {
        "map": (nmap, Vb),
        "energy": (lambda z: energy(z0, z), nmap(Vb)),
        "integrability": (integ, nmap(Vb) * 1.01),
        "decoder_frames": (decoder, nmap(Vb) * 1.01),
    }
    for name, (fn, xb) in fns.items():
        assert (torch.func.vmap(fn)(xb) - fn(xb)).abs().max() <= 1e-13, name
        forward, reverse = torch.func.jacfwd(fn)(xb[1]), torch.func.jacrev(fn)(xb[1])
        assert (forward - reverse).abs().max() <= 1e-10 * max(1.0, float(reverse.abs().max())), name
    l0 = nmap(Vt)[: nmap.topo.n_edges]
    box = torch.full_like(l0, 0.1)
    J = torch.func.jacfwd(lambda u: admissible_lengths(u, l0, box))(torch.zeros_like(l0))
    assert (J - torch.diag(l0)).abs().max() <= 1e-15


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_cuda_matches_cpu_without_synchronisation(dtype):
    V, F = _mesh()
    cpu, shape_cpu = _pipelines(V, F, "cpu", dtype)
    gpu, shape_gpu = _pipelines(V, F, "cuda", dtype)
    for fn, x in gpu.values():
        _run(fn, x, shape_gpu)  # warm caches (index tensors are copied to the device once, here)
    torch.cuda.synchronize()
    outputs = {}
    torch.cuda.set_sync_debug_mode("error")
    try:
        for name, (fn, x) in gpu.items():
            outputs[name] = _run(fn, x, shape_gpu)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    for name, (fn, x) in cpu.items():
        ref = _run(fn, x, shape_cpu)
        out = outputs[name]
        assert out.dtype == dtype and out.device.type == "cuda"
        assert (out.cpu() - ref).abs().max() <= tol * max(1.0, float(ref.abs().max())), name


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_cuda_inputs_to_the_solver_boundaries():
    from nric.nn import DiscreteGeodesic, geodesic_path

    V, F = procedural_meshes()["octahedron"]
    A = torch.tensor(V, device="cuda", requires_grad=True)
    B = (A.detach() * torch.tensor([1.0, 0.9, 1.2], device="cuda")).requires_grad_()
    Z = geodesic_path(A, B, F, 2)
    assert Z.device.type == "cuda"
    Z.sum().backward()
    assert A.grad.device.type == "cuda" and torch.isfinite(A.grad).all()
    geo = DiscreteGeodesic(A.detach(), B.detach(), F, 2).cuda()
    geo.solve()
    assert geo.z_inner.device.type == "cuda"
    out = NRICDecoder(F, reference=V).cuda()(Z[1])
    assert out.device.type == "cuda"


def test_torch_func_on_a_mesh_without_interior_edges():
    """A single triangle: no dihedral slots to fill, the forward and forward-mode rules still apply."""
    F = np.array([[0, 1, 2]])
    V = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.2, 0.9, 0.0]], dtype=torch.float64)
    nmap = NRICMap(F)
    Vb = torch.stack([V, 2 * V])
    assert (torch.func.vmap(nmap)(Vb) - nmap(Vb)).abs().max() == 0
    assert (torch.func.jacfwd(nmap)(V) - torch.func.jacrev(nmap)(V)).abs().max() <= 1e-15
    assert torch.autograd.gradcheck(nmap, (V.clone().requires_grad_(),), check_forward_ad=True)
