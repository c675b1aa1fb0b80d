/* main.c - the bonecap command-line tool: dispatches to subcommands. */
#include <stdio.h>
#include <string.h>

#include "clients/cmd.h"

#define BONECAP_VERSION "0.1.0"

static const struct {
    const char *name;
    int (*fn)(int, char **);
    const char *help;
} cmds[] = {
    {"c3d", cmd_c3d, "c3d info FILE | c3d dump FILE [--frames A:B]   inspect a C3D/TRC recording"},
    {"calibrate", cmd_calibrate,
     "calibrate static|generic|rom|mri|twist ... -o subject.json   build a subject"},
    {"solve", cmd_solve, "solve TRIAL.c3d --subject S.json [...]   bone poses for every frame"},
    {"replay", cmd_replay,
     "replay TRIAL.c3d --to HOST:PORT [--speed X] [--loop] [...]   recording as a live UDP feed"},
    {"tail", cmd_tail,
     "tail [ws://HOST:PORT/stream | udp://HOST:PORT] [--json] [...]   print a live stream"},
    {"mri", cmd_mri,
     "mri info|segment|mesh|markers ...   subject model from an MRI volume (docs/mri.md)"},
    {"rbft", cmd_rbft,
     "rbft --generic FILE --target FILE [...] -o OUT   fit a generic bone by 3-D RBF transform"},
    {"synth", cmd_synth,
     "synth --model FILE --motion walk|twist|rom [...] -o DIR   synthetic session"},
};

static void usage(FILE *f)
{
    fprintf(f, "usage: bonecap COMMAND [ARGS]\n\ncommands:\n");
    for (size_t i = 0; i < sizeof cmds / sizeof cmds[0]; i++)
        fprintf(f, "  %s\n", cmds[i].help);
    fprintf(f, "\n  bonecap COMMAND --help   options of one command\n"
               "  bonecap --version\n");
}

int main(int argc, char **argv)
{
    if (argc < 2) {
        usage(stderr);
        return 2;
    }
    if (!strcmp(argv[1], "--help") || !strcmp(argv[1], "-h") || !strcmp(argv[1], "help")) {
        usage(stdout);
        return 0;
    }
    if (!strcmp(argv[1], "--version")) {
        printf("bonecap %s\n", BONECAP_VERSION);
        return 0;
    }
    for (size_t i = 0; i < sizeof cmds / sizeof cmds[0]; i++)
        if (!strcmp(argv[1], cmds[i].name))
            return cmds[i].fn(argc - 1, argv + 1);
    fprintf(stderr, "bonecap: unknown command '%s'\n", argv[1]);
    usage(stderr);
    return 2;
}
