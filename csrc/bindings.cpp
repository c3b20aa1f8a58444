// pybind11 bindings of the C++ CPU kernels. paiworld/_cpp builds this extension and wraps
// the functions as torch.library custom ops (paiworld::*_cpp) with autograd and fake kernels.
#include <torch/csrc/utils/pybind.h>

#include "paiworld_cpu.h"

namespace py = pybind11;

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "paiworld C++ CPU kernels: Geo-RoPE, RoPE, RMSNorm + RoPE and the relation loss, "
            "forward and backward";
  m.def("geo_rope", &paiworld::geo_rope, py::call_guard<py::gil_scoped_release>(),
        "Geo-RoPE of x (B, S, H, D); inverse=True rotates by -theta (the backward)",
        py::arg("x"), py::arg("rays"), py::arg("pose"), py::arg("ray_freqs"),
        py::arg("pose_freqs"), py::arg("num_views"), py::arg("interleaved"),
        py::arg("inverse"));
  m.def("geo_rope_qk", &paiworld::geo_rope_qk, py::call_guard<py::gil_scoped_release>(),
        "Geo-RoPE of q and k with one geometry; inverse=True rotates by -theta",
        py::arg("q"), py::arg("k"), py::arg("rays"), py::arg("pose"), py::arg("ray_freqs"),
        py::arg("pose_freqs"), py::arg("num_views"), py::arg("interleaved"),
        py::arg("inverse"));
  m.def("rope", &paiworld::rope, py::call_guard<py::gil_scoped_release>(),
        "RoPE of x (B, S, H, D) by angles (B or 1, S, rotary_dim/2); inverse=True rotates by "
        "-angle (the backward)",
        py::arg("x"), py::arg("angles"), py::arg("interleaved"), py::arg("rotary_dim"),
        py::arg("inverse"));
  m.def("rope_qk", &paiworld::rope_qk, py::call_guard<py::gil_scoped_release>(),
        "RoPE of q and k with one set of angles; inverse=True rotates by -angle",
        py::arg("q"), py::arg("k"), py::arg("angles"), py::arg("interleaved"),
        py::arg("rotary_dim"), py::arg("inverse"));
  m.def("qk_norm_rope", &paiworld::qk_norm_rope, py::call_guard<py::gil_scoped_release>(),
        "Per-head RMSNorm then rotary embedding of q and k by angles (B or 1, S, D/2)",
        py::arg("q"), py::arg("k"), py::arg("q_weight"), py::arg("k_weight"), py::arg("eps"),
        py::arg("angles"), py::arg("layout"));
  m.def("qk_norm_rope_backward", &paiworld::qk_norm_rope_backward,
        py::call_guard<py::gil_scoped_release>(),
        "Backward of qk_norm_rope: dq, dk and the two weights' gradients",
        py::arg("grad_q"), py::arg("grad_k"), py::arg("q"), py::arg("k"), py::arg("q_weight"),
        py::arg("k_weight"), py::arg("eps"), py::arg("angles"), py::arg("layout"));
  m.def("relation_loss", &paiworld::relation_loss, py::call_guard<py::gil_scoped_release>(),
        "Relation loss of f_model (G, M, C1) against f_teacher (G, M, C2) at anchors (G, K); "
        "with compute_grad also d loss / d f_model, computed in the same pass",
        py::arg("f_model"), py::arg("f_teacher"), py::arg("anchors"), py::arg("beta"),
        py::arg("compute_grad"));
}
