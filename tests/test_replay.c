/* test_replay.c - `bonecap replay` end to end: a C3D written here is sent to
 * a UDP socket bound by the test, every datagram is decoded with
 * protocol/ingest, and what arrives is compared with the file: description
 * first, every frame in order with the file's numbers, coordinates
 * float-exact, missing markers occluded, paced at rate x speed. Runs
 * build/bonecap. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <netinet/in.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include "protocol/ingest.h"
#include "protocol/trial.h"
#include "tests/testdata.h"
#include "tests/testutil.h"

/* build/bonecap, or the one of the build tree this test runs from. */
static char bonecap[512];

static char tmpdir[64];
static char small_c3d[128], big_c3d[128];

/* ---- fixture: 2 subjects + a model output + an unlabelled point ---- */

#define NF 60
#define FIRST 11
#define RATE 100.0
static const char *const labels[] = {"Alice:LASI", "Alice:RASI", "Alice:PELO", "Alice:LKNE",
                                     "Bob:LASI",   "Bob:HEAD",   "*7"};
#define NP (sizeof labels / sizeof labels[0])
static float xyz[NF * NP * 3];

static bool missing(size_t f, size_t p)
{
    return (p == 1 && f % 7 == 3) || (p == 5 && f >= 20 && f < 25);
}

static void write_file(const char *path, const uint8_t *buf, size_t len)
{
    FILE *f = fopen(path, "wb");
    assert_non_null(f);
    assert_int_equal(fwrite(buf, 1, len, f), len);
    assert_int_equal(fclose(f), 0);
}

static int setup(void **state)
{
    snprintf(tmpdir, sizeof tmpdir, "/tmp/bonecap-replay-XXXXXX");
    assert_non_null(mkdtemp(tmpdir));
    /* Values with fractional bits so a float -> double -> float slip shows. */
    for (size_t f = 0; f < NF; f++)
        for (size_t p = 0; p < NP; p++)
            for (int k = 0; k < 3; k++)
                xyz[(f * NP + p) * 3 + k] =
                    missing(f, p)
                        ? NAN
                        : (float)(100.0 * (double)p + 1.1 * k + 0.123457 * (double)f - 417.3);
    proto_c3d_spec spec = {RATE, FIRST, NF, NP, labels, xyz, NULL, 84, false};
    uint8_t *buf;
    size_t len;
    assert_int_equal(proto_c3d_write(&spec, &buf, &len, NULL), 0);
    snprintf(small_c3d, sizeof small_c3d, "%s/small.c3d", tmpdir);
    write_file(small_c3d, buf, len);
    free(buf);

    /* One subject with 150 markers: a frame of about 2 KB, two fragments. */
    enum { BN = 150, BF = 5 };
    static char names[BN][16];
    static const char *bl[BN];
    static float bxyz[BF * BN * 3];
    for (size_t p = 0; p < BN; p++) {
        snprintf(names[p], sizeof names[p], "Big:M%03zu", p);
        bl[p] = names[p];
    }
    for (size_t i = 0; i < sizeof bxyz / sizeof bxyz[0]; i++)
        bxyz[i] = (float)i * 0.5f + 0.25f;
    proto_c3d_spec bspec = {250.0, 1, BF, BN, bl, bxyz, NULL, 84, false};
    assert_int_equal(proto_c3d_write(&bspec, &buf, &len, NULL), 0);
    snprintf(big_c3d, sizeof big_c3d, "%s/big.c3d", tmpdir);
    write_file(big_c3d, buf, len);
    free(buf);
    return 0;
}

static int teardown(void **state) { return tu_remove_tree(tmpdir); }

/* ---- running bonecap while receiving ---- */

/* A loopback UDP socket with room for a fast replay's burst. */
static int udp_bind(int *port)
{
    int fd = tu_bind(SOCK_DGRAM, port);
    int big = 8 << 20;
    setsockopt(fd, SOL_SOCKET, SO_RCVBUF, &big, sizeof big);
    return fd;
}

/* What the receiver saw. */
#define MAXF 4096
typedef struct rx {
    size_t ndesc, nframes, nfragmented, ndgrams;
    bool desc_first;
    uint64_t session;
    bool one_session;
    uint32_t seq_first, seq_last;
    bool seq_consecutive;
    proto_ingest_layout *layout;
    uint32_t frame_numbers[MAXF];
    proto_ingest_frame *frames[16]; /* the first 16 frames, decoded */
    proto_ingest_frame *scratch;
    bool all_match_layout;
    uint64_t cap_min, cap_max;
} rx;

static void rx_init(rx *r)
{
    memset(r, 0, sizeof *r);
    r->layout = proto_ingest_layout_new(16, 1024);
    r->scratch = proto_ingest_frame_new(16, 1024, 64);
    assert_non_null(r->layout);
    assert_non_null(r->scratch);
    r->one_session = r->seq_consecutive = r->all_match_layout = true;
    r->cap_min = UINT64_MAX;
}

static void rx_fini(rx *r)
{
    for (size_t i = 0; i < 16; i++)
        proto_ingest_frame_free(r->frames[i]);
    proto_ingest_frame_free(r->scratch);
    proto_ingest_layout_free(r->layout);
}

static void rx_message(rx *r, const proto_ingest_msg *m)
{
    if (r->ndesc + r->nframes == 0) {
        r->desc_first = m->type == PROTO_INGEST_T_DESC;
        r->session = m->session;
        r->seq_first = r->seq_last = m->seq;
    } else {
        if (m->session != r->session)
            r->one_session = false;
        if (m->seq != r->seq_last + 1)
            r->seq_consecutive = false;
        r->seq_last = m->seq;
    }
    if (m->frag_count > 1)
        r->nfragmented++;
    proto_error err;
    memset(&err, 0, sizeof err);
    if (m->type == PROTO_INGEST_T_DESC) {
        int rc = proto_ingest_desc_decode(m->payload, m->len, r->layout, &err);
        if (rc != 0)
            fail_msg("description: %s at %ld", err.msg, err.offset);
        r->ndesc++;
        return;
    }
    assert_int_equal(m->type, PROTO_INGEST_T_FRAME);
    proto_ingest_frame *f = r->nframes < 16 ? proto_ingest_frame_new(16, 1024, 64) : r->scratch;
    assert_non_null(f);
    int rc = proto_ingest_frame_decode(m->payload, m->len, f, &err);
    if (rc != 0)
        fail_msg("frame: %s at %ld", err.msg, err.offset);
    if (proto_ingest_frame_matches(f, r->layout, &err) != 0)
        r->all_match_layout = false;
    if (f->capture_ns < r->cap_min)
        r->cap_min = f->capture_ns;
    if (f->capture_ns > r->cap_max)
        r->cap_max = f->capture_ns;
    assert_true(r->nframes < MAXF);
    r->frame_numbers[r->nframes] = f->frame_number;
    if (r->nframes < 16)
        r->frames[r->nframes] = f;
    r->nframes++;
}

/* Runs bonecap with argv (NULL-terminated, without the binary) while
 * receiving on fd until it exits and the socket is drained. Returns the
 * exit status. */
static int run_replay(int fd, const char *const *args, rx *r)
{
    char *argv[32];
    size_t n = 0;
    argv[n++] = bonecap;
    for (; args[n - 1] && n < 31; n++)
        argv[n] = (char *)args[n - 1];
    argv[n] = NULL;
    proto_reasm_config cfg = {16, PROTO_INGEST_MSG_MAX, 32};
    proto_reasm *ra;
    assert_int_equal(proto_reasm_new(&cfg, &ra), 0);
    pid_t pid = tu_spawn(argv, tmpdir, "");
    int status = -1;
    bool exited = false;
    int64_t limit = tu_mono_ns() + 60 * 1000000000LL;
    uint8_t d[2048];
    for (;;) {
        struct pollfd p = {fd, POLLIN, 0};
        int pr = poll(&p, 1, exited ? 50 : 20);
        if (pr > 0) {
            ssize_t len = recv(fd, d, sizeof d, 0);
            assert_true(len > 0);
            r->ndgrams++;
            proto_ingest_msg m;
            proto_error err;
            memset(&err, 0, sizeof err);
            int rc = proto_reasm_push(ra, d, (size_t)len, &m, &err);
            if (rc < 0)
                fail_msg("datagram %zu rejected: %s at %ld", r->ndgrams, err.msg, err.offset);
            if (rc == 1)
                rx_message(r, &m);
            continue;
        }
        if (exited)
            break; /* drained: 50 ms without a datagram after the exit */
        if (waitpid(pid, &status, WNOHANG) == pid)
            exited = true;
        if (tu_mono_ns() > limit) {
            kill(pid, SIGKILL);
            waitpid(pid, &status, 0);
            fail_msg("bonecap replay did not finish in 60 s");
        }
    }
    proto_reasm_free(ra);
    return WIFEXITED(status) ? WEXITSTATUS(status) : 128;
}

static const float *file_xyz(size_t f, size_t p) { return xyz + (f * NP + p) * 3; }

/* ---- tests ---- */

static void test_replay_sends_description_then_every_frame_exactly(void **state)
{
    int port, fd = udp_bind(&port);
    char to[64];
    snprintf(to, sizeof to, "127.0.0.1:%d", port);
    rx r;
    rx_init(&r);
    int64_t t0 = tu_real_ns();
    const char *args[] = {"replay", small_c3d,   "--to",   to,  "--speed",
                          "10",     "--session", "0x5eed", NULL};
    assert_int_equal(run_replay(fd, args, &r), 0);
    int64_t t1 = tu_real_ns();

    assert_true(r.desc_first);
    assert_true(r.one_session);
    assert_int_equal(r.session, 0x5eed);
    assert_true(r.seq_consecutive);
    assert_true(r.all_match_layout);
    assert_int_equal(r.nframes, NF);
    assert_int_equal(r.nfragmented, 0);
    for (size_t i = 0; i < NF; i++)
        assert_int_equal(r.frame_numbers[i], FIRST + i);
    assert_true(r.cap_min >= (uint64_t)t0 && r.cap_max <= (uint64_t)t1);

    /* Layout: two subjects by prefix, labelled markers only (PELO is a
     * model output, *7 unlabelled), in file order. */
    proto_ingest_layout *l = r.layout;
    assert_int_equal(l->nsubjects, 2);
    assert_string_equal(l->subjects[0].name, "Alice");
    assert_int_equal(l->subjects[0].nmarkers, 3);
    assert_string_equal(l->markers[0], "LASI");
    assert_string_equal(l->markers[1], "RASI");
    assert_string_equal(l->markers[2], "LKNE");
    assert_string_equal(l->subjects[1].name, "Bob");
    assert_int_equal(l->subjects[1].nmarkers, 2);
    assert_string_equal(l->markers[3], "LASI");
    assert_string_equal(l->markers[4], "HEAD");
    assert_int_not_equal(l->layout_id, 0);

    /* Coordinates float-exact, occluded where the file has NaN. */
    static const size_t point_of[5] = {0, 1, 3, 4, 5};
    for (size_t i = 0; i < 16; i++) {
        const proto_ingest_frame *f = r.frames[i];
        assert_int_equal(f->layout_id, l->layout_id);
        assert_true(f->rate == RATE);
        assert_int_equal(f->nmarkers, 5);
        for (size_t m = 0; m < 5; m++) {
            const proto_ingest_marker *mk = &f->markers[m];
            if (missing(i, point_of[m])) {
                assert_int_equal(mk->flags, PROTO_MARKER_OCCLUDED);
                continue;
            }
            const float *c = file_xyz(i, point_of[m]);
            assert_int_equal(mk->flags, 0);
            assert_memory_equal(&mk->x, &c[0], sizeof(float));
            assert_memory_equal(&mk->y, &c[1], sizeof(float));
            assert_memory_equal(&mk->z, &c[2], sizeof(float));
        }
        /* the unlabelled point travels as an unlabelled marker */
        assert_int_equal(f->nunlabelled, 1);
        assert_memory_equal(&f->unlabelled[0].x, &file_xyz(i, 6)[0], sizeof(float));
    }
    /* Timecode at 100 Hz counts 25 fps frames with 4 subframes: index 7 is
     * 00:00:00:01 subframe 3. */
    const proto_ingest_frame *f7 = r.frames[7];
    assert_int_equal(f7->tc.standard, PROTO_TC_25);
    assert_int_equal(f7->tc.seconds, 0);
    assert_int_equal(f7->tc.frames, 1);
    assert_int_equal(f7->tc.subframe, 3);

    /* Paced: 59 intervals of 1 ms at 100 Hz x 10, measured on the sender's
     * capture stamps (taken as each frame is sent), so a receiver that is
     * descheduled and drains its socket late cannot shrink the span. Loose
     * upper bound (shared CI machines stall), but a replay that ignores
     * pacing takes ~1 ms. */
    double span = (double)(r.cap_max - r.cap_min) / 1e9;
    assert_true(span > 0.059 * 0.8);
    assert_true(span < 0.059 + 1.0);

    tu_assert_file_has(tmpdir, "out", "BENCH replay_jitter_us_p99 ");
    tu_assert_file_has(tmpdir, "out", "BENCH replay_frames 60 frames");
    tu_assert_file_has(tmpdir, "err", "pacing jitter (send - deadline): mean ");
    rx_fini(&r);
    close(fd);
}

static void test_replay_honours_start_end_and_subject(void **state)
{
    int port, fd = udp_bind(&port);
    char to[64];
    snprintf(to, sizeof to, "127.0.0.1:%d", port);
    rx r;
    rx_init(&r);
    const char *args[] = {"replay",    small_c3d, "--to",    to,   "--speed",   "10",
                          "--start",   "20",      "--end",   "29", "--subject", "Bob",
                          "--rate-hz", "200",     "--quiet", NULL};
    assert_int_equal(run_replay(fd, args, &r), 0);
    assert_true(r.desc_first);
    assert_int_equal(r.nframes, 10);
    for (size_t i = 0; i < 10; i++)
        assert_int_equal(r.frame_numbers[i], 20 + i);
    assert_int_equal(r.layout->nsubjects, 1);
    assert_string_equal(r.layout->subjects[0].name, "Bob");
    assert_int_equal(r.frames[0]->nmarkers, 2);
    assert_int_equal(r.frames[0]->nunlabelled, 0);
    /* --rate-hz 200: frames say 200 Hz; frame 20 is 9 frames after the
     * file's first, 1 timecode frame (8 subframes each at 25 fps) + 1 */
    assert_true(r.frames[0]->rate == 200.0);
    assert_int_equal(r.frames[0]->tc.standard, PROTO_TC_25);
    assert_int_equal(r.frames[0]->tc.frames, 1);
    assert_int_equal(r.frames[0]->tc.subframe, 1);
    /* frame 20 is index 9 of the file; Bob's markers are points 4 and 5 */
    for (size_t i = 0; i < 10; i++)
        for (size_t m = 0; m < 2; m++) {
            assert_int_equal(r.frames[i]->markers[m].flags, 0);
            assert_memory_equal(&r.frames[i]->markers[m].z, &file_xyz(9 + i, 4 + m)[2],
                                sizeof(float));
        }
    rx_fini(&r);
    close(fd);
}

static void test_replay_loops_with_the_files_numbers(void **state)
{
    /* --loop runs until a signal; SIGINT after the second loop starts. */
    int port, fd = udp_bind(&port);
    char to[64];
    snprintf(to, sizeof to, "127.0.0.1:%d", port);
    char *argv[] = {bonecap,  "replay",  small_c3d, "--to",  to,   "--speed", "20",
                    "--loop", "--start", "11",      "--end", "15", NULL};
    pid_t pid = tu_spawn(argv, tmpdir, "");
    proto_reasm_config cfg = {16, PROTO_INGEST_MSG_MAX, 32};
    proto_reasm *ra;
    assert_int_equal(proto_reasm_new(&cfg, &ra), 0);
    rx r;
    rx_init(&r);
    uint8_t d[2048];
    int64_t limit = tu_mono_ns() + 20 * 1000000000LL;
    while (r.nframes < 12 && tu_mono_ns() < limit) {
        struct pollfd p = {fd, POLLIN, 0};
        if (poll(&p, 1, 100) <= 0)
            continue;
        ssize_t len = recv(fd, d, sizeof d, 0);
        proto_ingest_msg m;
        if (proto_reasm_push(ra, d, (size_t)len, &m, NULL) == 1)
            rx_message(&r, &m);
    }
    kill(pid, SIGINT);
    int status;
    assert_int_equal(waitpid(pid, &status, 0), pid);
    assert_true(WIFEXITED(status));
    assert_int_equal(WEXITSTATUS(status), 0);
    assert_true(r.nframes >= 12);
    for (size_t i = 0; i < 12; i++)
        assert_int_equal(r.frame_numbers[i], 11 + i % 5);
    assert_true(r.one_session);
    tu_assert_file_has(tmpdir, "err", "pacing jitter");
    proto_reasm_free(ra);
    rx_fini(&r);
    close(fd);
}

static void test_replay_fragments_frames_over_1200_bytes(void **state)
{
    int port, fd = udp_bind(&port);
    char to[64];
    snprintf(to, sizeof to, "127.0.0.1:%d", port);
    rx r;
    rx_init(&r);
    const char *args[] = {"replay", big_c3d, "--to", to, "--speed", "10", "--quiet", NULL};
    assert_int_equal(run_replay(fd, args, &r), 0);
    assert_int_equal(r.nframes, 5);
    /* every frame (150 x 13 bytes) fragments; the description (150 names
     * of 4 bytes) still fits one datagram */
    assert_int_equal(r.nfragmented, 5);
    assert_int_equal(r.layout->subjects[0].nmarkers, 150);
    assert_string_equal(r.layout->subjects[0].name, "Big");
    assert_string_equal(r.layout->markers[149], "M149");
    for (size_t i = 0; i < 5; i++) {
        assert_int_equal(r.frame_numbers[i], 1 + i);
        for (size_t m = 0; m < 150; m++) {
            float want = (float)((i * 150 + m) * 3) * 0.5f + 0.25f;
            assert_memory_equal(&r.frames[i]->markers[m].x, &want, sizeof want);
        }
    }
    rx_fini(&r);
    close(fd);
}

static void test_replay_bad_arguments_give_one_clear_line(void **state)
{
    char cmd[1200];
    snprintf(cmd, sizeof cmd, "%s replay", bonecap);
    assert_int_equal(tu_run(cmd, tmpdir), 2);
    tu_assert_file_has(tmpdir, "err", "bonecap replay: no recording given");

    snprintf(cmd, sizeof cmd, "%s replay %s", bonecap, small_c3d);
    assert_int_equal(tu_run(cmd, tmpdir), 2);
    tu_assert_file_has(tmpdir, "err", "bonecap replay: --to HOST:PORT is required");

    snprintf(cmd, sizeof cmd, "%s replay %s --to 127.0.0.1:9 --speed 0", bonecap, small_c3d);
    assert_int_equal(tu_run(cmd, tmpdir), 2);
    tu_assert_file_has(tmpdir, "err",
                       "bonecap replay: --speed: expected a number in (0, 1000], got '0'");

    snprintf(cmd, sizeof cmd, "%s replay %s --to 127.0.0.1:99999", bonecap, small_c3d);
    assert_int_equal(tu_run(cmd, tmpdir), 2);
    tu_assert_file_has(tmpdir, "err",
                       "bonecap replay: --to: expected HOST:PORT, got '127.0.0.1:99999'");

    snprintf(cmd, sizeof cmd, "%s replay %s --to 127.0.0.1:9 --start 30 --end 20", bonecap,
             small_c3d);
    assert_int_equal(tu_run(cmd, tmpdir), 2);
    tu_assert_file_has(tmpdir, "err", "bonecap replay: --start 30 is after --end 20");

    snprintf(cmd, sizeof cmd, "%s replay %s --to 127.0.0.1:9 --start 500", bonecap, small_c3d);
    assert_int_equal(tu_run(cmd, tmpdir), 1);
    tu_assert_file_has(tmpdir, "err", "frames 500:70 are outside the file's 11:70");

    snprintf(cmd, sizeof cmd, "%s replay %s --to 127.0.0.1:9 --subject Carol", bonecap, small_c3d);
    assert_int_equal(tu_run(cmd, tmpdir), 1);
    tu_assert_file_has(tmpdir, "err", "no subject 'Carol' (the file has: Alice Bob)");

    snprintf(cmd, sizeof cmd, "%s replay %s/none.c3d --to 127.0.0.1:9", bonecap, tmpdir);
    assert_int_equal(tu_run(cmd, tmpdir), 1);
    tu_assert_file_has(tmpdir, "err", "none.c3d: No such file or directory");

    snprintf(cmd, sizeof cmd, "%s replay %s --to no-such-host.invalid:5000", bonecap, small_c3d);
    assert_int_equal(tu_run(cmd, tmpdir), 1);
    tu_assert_file_has(tmpdir, "err", "bonecap replay: --to no-such-host.invalid:5000: ");

    snprintf(cmd, sizeof cmd, "%s replay %s --to 127.0.0.1:9 --bogus 1", bonecap, small_c3d);
    assert_int_equal(tu_run(cmd, tmpdir), 2);
    tu_assert_file_has(tmpdir, "err", "bonecap replay: unknown option --bogus");

    snprintf(cmd, sizeof cmd, "%s replay --help", bonecap);
    assert_int_equal(tu_run(cmd, tmpdir), 0);
    tu_assert_file_has(tmpdir, "out", "usage: bonecap replay");
}

static void test_replay_real_recording_arrives_complete(void **state)
{
    TD_REQUIRE();
    char path[512];
    td_path(path, sizeof path, "c3d/pyCGM/Movement_trial.c3d");
    if (access(path, R_OK) != 0) {
        fprintf(stderr, "skip: %s absent\n", path);
        skip();
    }
    uint8_t *buf;
    size_t len;
    FILE *fp = fopen(path, "rb");
    assert_non_null(fp);
    fseek(fp, 0, SEEK_END);
    len = (size_t)ftell(fp);
    fseek(fp, 0, SEEK_SET);
    buf = malloc(len);
    assert_non_null(buf);
    assert_int_equal(fread(buf, 1, len, fp), len);
    fclose(fp);
    proto_trial *t;
    assert_int_equal(proto_trial_read(buf, len, 0, &t, NULL), 0);
    free(buf);

    int port, fd = udp_bind(&port);
    char to[64];
    snprintf(to, sizeof to, "127.0.0.1:%d", port);
    rx r;
    rx_init(&r);
    const char *args[] = {"replay", path, "--to", to, "--speed", "20", "--quiet", NULL};
    assert_int_equal(run_replay(fd, args, &r), 0);
    assert_true(r.desc_first);
    assert_int_equal(t->nframes, 323);
    assert_int_equal(r.nframes, 323);
    for (size_t i = 0; i < r.nframes; i++)
        assert_int_equal(r.frame_numbers[i], (uint32_t)(t->first_frame + (long)i));
    assert_true(r.all_match_layout);
    /* the first frame's first marker equals the file's */
    const char *name = r.layout->markers[0];
    long p = -1;
    for (size_t k = 0; k < t->npoints && p < 0; k++)
        if (!strcmp(t->names[k], name) && t->kinds[k] == PROTO_POINT_MARKER)
            p = (long)k;
    assert_true(p >= 0);
    const float *c = proto_trial_xyz(t, 0, (size_t)p);
    if (isnan(c[0]))
        assert_int_equal(r.frames[0]->markers[0].flags, PROTO_MARKER_OCCLUDED);
    else
        assert_memory_equal(&r.frames[0]->markers[0].x, &c[0], sizeof(float));
    proto_trial_free(t);
    rx_fini(&r);
    close(fd);
}

int main(int argc, char **argv)
{
    (void)argc;
    tu_find_binary(bonecap, sizeof bonecap, argv[0], "bonecap");
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_replay_sends_description_then_every_frame_exactly),
        cmocka_unit_test(test_replay_honours_start_end_and_subject),
        cmocka_unit_test(test_replay_loops_with_the_files_numbers),
        cmocka_unit_test(test_replay_fragments_frames_over_1200_bytes),
        cmocka_unit_test(test_replay_bad_arguments_give_one_clear_line),
        cmocka_unit_test(test_replay_real_recording_arrives_complete),
    };
    return cmocka_run_group_tests(tests, setup, teardown);
}
