/* http_get.h - one HTTP/1.1 GET against a loopback port, for the suites and
 * benchmarks that watch a running bonecapd (GET /health). Static inline, no
 * test framework: returns NULL on any failure. */
#ifndef BONECAP_TESTS_HTTP_GET_H
#define BONECAP_TESTS_HTTP_GET_H

#include <arpa/inet.h>
#include <jansson.h>
#include <netinet/in.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <unistd.h>

/* GET path on 127.0.0.1:port with a 2 s receive timeout. Returns the
 * response body, malloc'd and NUL-terminated, or NULL. */
static inline char *http_get_body(int port, const char *path)
{
    int fd = socket(AF_INET, SOCK_STREAM, 0);
    if (fd < 0)
        return NULL;
    struct timeval tv = {2, 0};
    setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
    struct sockaddr_in a = {.sin_family = AF_INET,
                            .sin_port = htons((uint16_t)port),
                            .sin_addr.s_addr = htonl(INADDR_LOOPBACK)};
    if (connect(fd, (struct sockaddr *)&a, sizeof a) != 0) {
        close(fd);
        return NULL;
    }
    char req[256];
    int n =
        snprintf(req, sizeof req, "GET %s HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n", path);
    if (n < 0 || write(fd, req, (size_t)n) != n) {
        close(fd);
        return NULL;
    }
    size_t cap = 1 << 16, len = 0;
    char *b = malloc(cap);
    ssize_t r;
    while (b && (r = read(fd, b + len, cap - len - 1)) > 0) {
        len += (size_t)r;
        if (len + 1 == cap) {
            char *nb = realloc(b, cap * 2);
            if (!nb) {
                free(b);
                b = NULL;
                break;
            }
            b = nb;
            cap *= 2;
        }
    }
    close(fd);
    if (!b)
        return NULL;
    b[len] = 0;
    char *body = strstr(b, "\r\n\r\n");
    if (!body) {
        free(b);
        return NULL;
    }
    memmove(b, body + 4, strlen(body + 4) + 1);
    return b;
}

/* GET path and parse the body as JSON; NULL on failure. */
static inline json_t *http_get_json(int port, const char *path)
{
    char *b = http_get_body(port, path);
    if (!b)
        return NULL;
    json_t *j = json_loads(b, 0, NULL);
    free(b);
    return j;
}

#endif
