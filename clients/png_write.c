/* png_write.c - PNG writer over libpng (see png_write.h).
 *
 * libpng reports errors by longjmp to the setjmp point, so everything that
 * must survive the jump (the FILE, the row pointers) is volatile or
 * allocated before setjmp, and the one cleanup path frees it. */
#include <errno.h>
#include <png.h>
#include <setjmp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "clients/png_write.h"

typedef struct png_ctx {
    char *err;
    size_t errlen;
    const char *path;
} png_ctx;

static void set_err(char *err, size_t errlen, const char *path, const char *why)
{
    if (err && errlen)
        snprintf(err, errlen, "%s: %s", path, why);
}

static void on_error(png_structp png, png_const_charp msg)
{
    png_ctx *c = png_get_error_ptr(png);
    set_err(c->err, c->errlen, c->path, msg);
    png_longjmp(png, 1);
}

static void on_warning(png_structp png, png_const_charp msg)
{
    (void)png;
    (void)msg;
}

int cli_png_write(const char *path, const uint8_t *px, size_t w, size_t h, int channels, char *err,
                  size_t errlen)
{
    if (!path || !px || w == 0 || h == 0 || w > 0x7fffffff || h > 0x7fffffff ||
        (channels != CLI_PNG_GREY && channels != CLI_PNG_RGB)) {
        set_err(err, errlen, path ? path : "(null)", "bad picture size or channel count");
        return -1;
    }
    png_ctx ctx = {err, errlen, path};
    png_bytep *rows = malloc(h * sizeof *rows);
    if (!rows) {
        set_err(err, errlen, path, "out of memory");
        return -1;
    }
    for (size_t y = 0; y < h; y++)
        rows[y] = (png_bytep)(px + y * w * (size_t)channels);
    FILE *volatile f = fopen(path, "wb");
    if (!f) {
        set_err(err, errlen, path, strerror(errno));
        free(rows);
        return -1;
    }
    png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, &ctx, on_error, on_warning);
    png_infop info = png ? png_create_info_struct(png) : NULL;
    volatile int rc = -1;
    if (!png || !info) {
        set_err(err, errlen, path, "out of memory");
        goto fail;
    }
    if (setjmp(png_jmpbuf(png)))
        goto fail;
    png_init_io(png, f);
    png_set_IHDR(png, info, (png_uint_32)w, (png_uint_32)h, 8,
                 channels == CLI_PNG_RGB ? PNG_COLOR_TYPE_RGB : PNG_COLOR_TYPE_GRAY,
                 PNG_INTERLACE_NONE, PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
    png_set_compression_level(png, 3);
    png_write_info(png, info);
    png_write_image(png, rows);
    png_write_end(png, info);
    rc = 0;
fail:
    png_destroy_write_struct(png ? &png : NULL, info ? &info : NULL);
    if (fclose(f) != 0 && rc == 0) {
        set_err(err, errlen, path, strerror(errno));
        rc = -1;
    }
    if (rc != 0)
        remove(path);
    free(rows);
    return rc;
}
