#ifndef JAXAUV_GOLDEN_PARAMS_H
#define JAXAUV_GOLDEN_PARAMS_H

#include "controller.h"
#include "estimator.h"
#include "golden.h"

/* Fill the controller's and the estimator's parameters from a golden-vector header (zeroing the rest). */
void golden_params(const golden_header_t *h, ctl_params_t *cp, est_params_t *ep);

/* The estimator's and the controller's inputs of one recorded tick. */
void golden_inputs(const golden_record_t *r, est_in_t *ein, ctl_in_t *cin);

#endif
