/* The few I/O calls the golden replay needs: stdio on the host, semihosting on the M3 under QEMU. */
#ifndef FW_GOLDEN_IO_H
#define FW_GOLDEN_IO_H

#include <stddef.h>

int gv_open(const char *path);                 /* < 0 on failure */
long gv_read(int fd, void *buf, size_t n);     /* bytes read */
void gv_print(const char *s);
void gv_exit(int status);
int gv_args(char *buf, size_t n);              /* the command line (the file name), 0 on success */

/* one mismatching value (the host build prints the first few with GOLDEN_VERBOSE set) */
void gv_report(const char *name, unsigned tick, int index, float got, float want, unsigned ulp);

#endif
