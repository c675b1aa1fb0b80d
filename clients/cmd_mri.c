/* cmd_mri.c - `bonecap mri info|segment|mesh|markers`: dispatch to the
 * verbs of the MRI workflow (docs/mri.md). */
#include <stdio.h>
#include <string.h>

#include "clients/cmd.h"
#include "clients/mri_cmds.h"

static const struct {
    const char *verb;
    int (*fn)(int, char **);
    const char *help;
} verbs[] = {
    {"info", mri_info_main, "mri info VOL   dimensions, spacing, orientation, intensity range"},
    {"segment", mri_segment_main,
     "mri segment VOL --bone NAME=X,Y,Z ... [--skin] -o labels.nii.gz [--png DIR]"},
    {"mesh", mri_mesh_main, "mri mesh labels.nii.gz -o DIR   closed surfaces per label"},
    {"markers", mri_markers_main, "mri markers VOL -o markers.json   capsule markers on the skin"},
};

static void usage(FILE *f)
{
    fprintf(f, "usage:\n");
    for (size_t i = 0; i < sizeof verbs / sizeof verbs[0]; i++)
        fprintf(f, "  bonecap %s\n", verbs[i].help);
    fprintf(f, "\nVOL is a NIfTI-1/2 file (.nii, .nii.gz) or a DICOM series folder.\n"
               "  bonecap mri VERB --help   options of one verb\n");
}

int cmd_mri(int argc, char **argv)
{
    if (argc < 2) {
        usage(stderr);
        return 2;
    }
    if (!strcmp(argv[1], "--help") || !strcmp(argv[1], "-h")) {
        usage(stdout);
        return 0;
    }
    for (size_t i = 0; i < sizeof verbs / sizeof verbs[0]; i++)
        if (!strcmp(argv[1], verbs[i].verb))
            return verbs[i].fn(argc - 1, argv + 1);
    fprintf(stderr, "bonecap mri: unknown verb '%s'\n", argv[1]);
    usage(stderr);
    return 2;
}
