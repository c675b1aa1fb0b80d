/* mri_markers.c - placeholder until its module lands (issue 4). */
#include <stdio.h>

#include "clients/mri_cmds.h"

int mri_markers_main(int argc, char **argv)
{
    (void)argc;
    fprintf(stderr, "bonecap: %s: not built yet\n", argv[0]);
    return 2;
}
