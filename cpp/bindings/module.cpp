// The private extension module stlrob._core; the public API is the Python package.
#include <pybind11/pybind11.h>

namespace py = pybind11;

void register_monitor(py::module_& m);

PYBIND11_MODULE(_core, m) {
  m.doc() = "stlrob's compiled STL monitor (private; use the stlrob package)";
  register_monitor(m);
}
