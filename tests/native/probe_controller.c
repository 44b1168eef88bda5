/* Test access to a native controller's step vectors (the parameter vector and the answer
 * check's input of its last solve), to compare them with the Python controller's. */
#include "nm_controller_impl.h"

const double *nm_probe_parameters(const nm_controller *c, int *size) {
  *size = c->h->p.size;
  return c->p;
}

const double *nm_probe_check_input(const nm_controller *c, int *size) {
  *size = c->h->check_in.size;
  return c->check_in;
}
