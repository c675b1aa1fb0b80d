/* calib_rom.h - `bonecap calibrate rom`: functional joint centres (SCoRE),
 * hinge axes (SARA) and skin-skid laws from a range-of-motion trial
 * (docs/functional.md). */
#ifndef BONECAP_CLIENTS_CALIB_ROM_H
#define BONECAP_CLIENTS_CALIB_ROM_H

/* argv[0] is "rom". Returns 0, 1 (failure) or 2 (misuse). */
int calib_rom_main(int argc, char **argv);

#endif
