/* segment.h - bone and skin segmentation of an MRI volume, slice by slice
 * (the study's section 5; the algorithm and its constants are described for
 * users in docs/mri.md).
 *
 * Each bone has one seed voxel or several: entries of the bones array with
 * the same name are seeds of one bone (one label). Each seed is found and
 * tracked on its own as below; the same bone's pixels are no barrier to it,
 * so the regions of its seeds merge, and the 3-D pass runs on their union.
 * In the seed's slice the bone is found by one
 * of two methods, then the seed follows it from slice to slice in both
 * directions (the next slice's seed is this slice's region centroid) until
 * the region vanishes or jumps implausibly:
 *   SHELL      long bones with a cortical shell: rays from the bright
 *              cancellous/marrow centre; the contour is where the intensity
 *              passes from the dark cortical ring to the mid-grey of muscle.
 *   THRESHOLD  complex bones: candidates are the top third of the slice's body
 *              intensities; a candidate with fewer than 16 candidates among
 *              the 48 others of its 7x7 window is dropped as sparse; the bone
 *              is the remaining candidate region nearest the seed, holes
 *              filled. When the seed is darker than the body's median (fat
 *              suppressed or water-excitation sequences, where marrow is
 *              dark) the candidates are the bottom third instead.
 *              In dark mode the bright lines around marrow (unsmoothed,
 *              grown by one pixel) are never candidates, and candidates
 *              lie within the body's row OR column spans (marrow a field
 *              of view cut leaves open at the border). Each THRESHOLD
 *              section is cut to 2 mm past the previous one, opened by a
 *              2 mm disc by reconstruction, closed by a 2 mm disc and its
 *              holes filled; a sudden growth is redone with a one-pixel
 *              bound; after tracking the bone is closed by a 2 mm ball in
 *              3-D, cavities filled, its largest 6-connected part kept
 *              (with several seeds also every part holding a seed).
 *   AUTO       SHELL when a dark ring surrounds a bright core at the seed,
 *              else THRESHOLD.
 * Every slice is first smoothed by a 3x3 median. The skin is the body
 * outline: Otsu threshold of the whole volume, per slice the largest
 * connected region, holes filled.
 *
 * Pure: no I/O, no globals, no threads; the same input gives the same bits. */
#ifndef BONECAP_SOLVER_SEGMENT_H
#define BONECAP_SOLVER_SEGMENT_H

#include <stddef.h>

#include "solver/subject.h" /* solver_error, SOLVER_NAME_MAX */
#include "solver/volume.h"

typedef enum solver_seg_method {
    SOLVER_SEG_AUTO,
    SOLVER_SEG_SHELL,
    SOLVER_SEG_THRESHOLD
} solver_seg_method;

/* "auto", "shell", "threshold" (or "?" for a value out of range). */
const char *solver_seg_method_name(solver_seg_method m);

typedef struct solver_seg_bone {
    char name[SOLVER_NAME_MAX];
    double seed[3]; /* voxel coordinates (i, j, k), may be fractional */
    solver_seg_method method;
} solver_seg_bone;

typedef struct solver_seg_opts {
    int skin;                                    /* also label the body outline as nbones + 1 */
    int slice_axis;                              /* 0, 1 or 2 (default 2 = k) */
    void (*progress_cb)(double done, void *arg); /* done in [0,1], may be NULL */
    void *arg;
} solver_seg_opts;

/* Defaults: no skin, slice axis 2, no progress callback. */
void solver_seg_opts_init(solver_seg_opts *o);

#define SOLVER_SEG_MAX_BONES 32

/* What solver_segment found. Indexes are label values: [1..n] the bones in
 * the order their names first appear (n = solver_seg_labels), [n + 1] the
 * skin, [0] the background. A bone with several seeds reports its first
 * seed's method and dark flag, the union of its seeds' slice ranges and the
 * sum of their overlaps. */
typedef struct solver_seg_report {
    size_t voxels[SOLVER_SEG_MAX_BONES + 2]; /* per label value (index = label) */
    double volume_mm3[SOLVER_SEG_MAX_BONES + 2];
    size_t first_slice[SOLVER_SEG_MAX_BONES + 1], last_slice[SOLVER_SEG_MAX_BONES + 1];
    solver_seg_method used[SOLVER_SEG_MAX_BONES + 1]; /* SHELL or THRESHOLD, never AUTO */
    int dark[SOLVER_SEG_MAX_BONES + 1];       /* THRESHOLD took the bottom third (dark bone) */
    size_t overlap[SOLVER_SEG_MAX_BONES + 1]; /* voxels this bone found that an earlier
                                                 bone had already taken (kept by it) */
} solver_seg_report;

/* Label values of seeds: writes label_of[b] in 1..n for each of
 * bones[0..nbones) (borrowed), the same value for entries with the same
 * name, numbered in the order names first appear. Returns n. */
size_t solver_seg_labels(const solver_seg_bone *bones, size_t nbones, size_t *label_of);

/* Segments img (borrowed) with the seeds bones[0..nbones) (borrowed; a name
 * repeated is another seed of the same bone; o borrowed, NULL for the
 * defaults). On success *labels is a new volume (free with
 * solver_volume_free) with img's geometry and values 0 (background), 1..n
 * the bones (solver_seg_labels), n + 1 the skin when o->skin; *rep
 * (optional) is filled. A voxel two bones claim keeps the earlier bone's
 * label.
 * Returns SOLVER_OK, or with err (optional) naming the bone and the seed:
 * SOLVER_EINVAL   a seed outside the volume or not finite, nbones (seeds) 0
 *                 or above SOLVER_SEG_MAX_BONES, a bad slice axis or method, a volume
 *                 thinner than 3 voxels across a slice;
 * SOLVER_EMISSING a seed not on any bone candidate (no region at the seed, or
 *                 SHELL asked where no dark ring surrounds a bright core);
 * SOLVER_ENOMEM.  Nothing is written on failure. */
int solver_segment(const solver_volume *img, const solver_seg_bone *bones, size_t nbones,
                   const solver_seg_opts *o, solver_volume **labels, solver_seg_report *rep,
                   solver_error *err);

/* Dice overlap 2|X n Y| / (|X| + |Y|) of label a in x and label b in y (same
 * dims; both borrowed). 1 when both are empty, NAN when the dims differ. */
double solver_dice(const solver_volume *x, float a, const solver_volume *y, float b);

#endif
