/* static_input.h - a static trial reduced to the input of calib_static().
 *
 * Shared by `bonecap calibrate static`, the solver benchmark and the tests,
 * so that they all calibrate from the same reduction:
 *   - the subject: the given name, else SUBJECTS:NAMES, else the first label
 *     prefix; when labels carry a prefix only that subject's points are used;
 *   - markers: one mean position per marker over the frame indices [i0, i1],
 *     ignoring missing samples (NaN when never seen); names are matched
 *     case-insensitively and the first of duplicates wins; names too long for
 *     a subject marker are left out;
 *   - outputs: modelled points and points whose names are Plug-in Gait
 *     outputs (cli_is_output_name), averaged the same way;
 *   - measurements: the non-zero numbers of the C3D PROCESSING group that
 *     calib_meas_find() knows, with source "c3d PROCESSING:NAME".
 * The marker diameter and the model are left at calib_input_init()'s
 * defaults for the caller to set.
 */
#ifndef BONECAP_CLIENTS_STATIC_INPUT_H
#define BONECAP_CLIENTS_STATIC_INPUT_H

#include <stdbool.h>
#include <stddef.h>

#include "protocol/trial.h"
#include "solver/calib.h"

typedef struct cli_static_input {
    calib_input in;       /* ready for calib_static(); points into the fields below */
    calib_point *markers; /* owned; in.nmarkers of them (callers may edit or drop) */
    calib_point *outputs; /* owned; in.noutputs of them */
    char name[64];        /* subject name, in.name points here; "" when unknown */
    char prefix[64];      /* label prefix whose points were used; "" = all points */
} cli_static_input;

/* Fills si from the frame indices [i0, i1] of t (indices past the last frame
 * are not read, so a trial without frames gives NaN everywhere); si.in
 * points into si, so si stays where it was initialised. Borrows t
 * and name (NULL: SUBJECTS:NAMES or the label prefix) only during the call;
 * use_outputs sets in.use_model_outputs. Returns 0, or -1 when out of memory
 * (nothing printed). Call cli_static_input_fini() in either case. */
int cli_static_input_init(cli_static_input *si, const proto_trial *t, size_t i0, size_t i1,
                          const char *name, bool use_outputs);

/* Frees what si owns. Accepts NULL; safe after a failed init. */
void cli_static_input_fini(cli_static_input *si);

/* True for Plug-in Gait model outputs and other computed points that are
 * not markers (LFEP, LHJC, LKneeAngles, CentreOfMass, *12 ...). */
bool cli_is_output_name(const char *name);

#endif
