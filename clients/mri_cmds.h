/* mri_cmds.h - the MRI subject-model commands of the bonecap CLI.
 * Each takes the arguments after its own verb (argv[0] is the verb) and
 * returns a process exit status, like the cmd_* functions of cmd.h. */
#ifndef BONECAP_CLIENTS_MRI_CMDS_H
#define BONECAP_CLIENTS_MRI_CMDS_H

int mri_info_main(int argc, char **argv);    /* mri info VOL */
int mri_segment_main(int argc, char **argv); /* mri segment VOL --bone N=X,Y,Z ... */
int mri_mesh_main(int argc, char **argv);    /* mri mesh labels.nii.gz -o DIR */
int mri_markers_main(int argc, char **argv); /* mri markers VOL -o markers.json */
int synth_mri_main(int argc, char **argv);   /* synth mri [--pose DEG] ... -o DIR */
int calib_mri_main(int argc, char **argv);   /* calibrate mri --volume VOL ... */
int calib_twist_main(int argc, char **argv); /* calibrate twist --pose 0:V0 ... */

#endif
