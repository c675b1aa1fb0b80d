/* vsk.h - Vicon subject files (.vsk): the subject parameters.
 *
 * A .vsk is XML. Its subject measurements are elements named Parameter or
 * StaticParameter (any element whose name ends in "Parameter") with a NAME
 * attribute and, when set, a VALUE attribute:
 *     <StaticParameter NAME="LeftKneeWidth" VALUE="105" PRIOR="120" .../>
 * Nothing else of the file is read (segments, markers, sticks). Parsed with
 * expat; no I/O here: the caller reads the file.
 */
#ifndef BONECAP_CLIENTS_VSK_H
#define BONECAP_CLIENTS_VSK_H

#include <stdbool.h>
#include <stddef.h>

typedef struct vsk_param {
    char name[64];
    double value; /* NAN when the element has no (numeric) VALUE */
    bool has_value;
} vsk_param;

typedef struct vsk_file {
    char model[64]; /* KinematicModel MODEL attribute, or "" */
    size_t nparams;
    vsk_param *params; /* in file order; owned */
} vsk_file;

/* Parses buf[0..len). On success returns 0 and *out is new (free with
 * vsk_free). On failure returns -1, *out is untouched and err (size bytes,
 * optional) holds "line N: reason". */
int vsk_parse(const char *buf, size_t len, vsk_file **out, char *err, size_t size);

/* Accepts NULL. */
void vsk_free(vsk_file *v);

/* Last parameter of that name (case-insensitive), or NULL. Borrowed. */
const vsk_param *vsk_find(const vsk_file *v, const char *name);

#endif
