/* cmd_rbft.c - placeholder until its module lands (issue 4). */
#include <stdio.h>

#include "clients/cmd.h"

int cmd_rbft(int argc, char **argv)
{
    (void)argc;
    fprintf(stderr, "bonecap: %s: not built yet\n", argv[0]);
    return 2;
}
