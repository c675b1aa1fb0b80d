/* png_write.h - 8-bit PNG pictures (RGB or greyscale) through libpng, for
 * the overlay pictures of `bonecap mri segment` and anything else that
 * wants to show a slice. Single-threaded use per call; no globals. */
#ifndef BONECAP_CLIENTS_PNG_WRITE_H
#define BONECAP_CLIENTS_PNG_WRITE_H

#include <stddef.h>
#include <stdint.h>

#define CLI_PNG_GREY 1 /* one byte per pixel */
#define CLI_PNG_RGB 3  /* three bytes per pixel, R G B */

/* Writes a w x h picture to path (created or truncated). px is borrowed:
 * h rows of w * channels bytes, top row first. channels is CLI_PNG_GREY or
 * CLI_PNG_RGB. Returns 0, or -1 with err (errlen bytes, may be NULL)
 * naming the file and the reason; a partly written file is removed. */
int cli_png_write(const char *path, const uint8_t *px, size_t w, size_t h, int channels, char *err,
                  size_t errlen);

#endif
