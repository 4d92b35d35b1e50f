/* golden_io over ARM semihosting (QEMU -semihosting-config enable=on,arg=FILE). */
#include <stdint.h>
#include <string.h>

#include "golden_io.h"

static int sh_call(int op, void *arg)
{
    register int r0 __asm__("r0") = op;
    register void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

#define SYS_OPEN 0x01
#define SYS_WRITE0 0x04
#define SYS_READ 0x06
#define SYS_GET_CMDLINE 0x15
#define SYS_EXIT_EXTENDED 0x20

int gv_open(const char *path)
{
    uint32_t args[3] = {(uint32_t)(uintptr_t)path, 1 /* "rb" */, (uint32_t)strlen(path)};
    return sh_call(SYS_OPEN, args);
}

long gv_read(int fd, void *buf, size_t n)
{
    uint32_t args[3] = {(uint32_t)fd, (uint32_t)(uintptr_t)buf, (uint32_t)n};
    return (long)n - sh_call(SYS_READ, args); /* returns the bytes NOT read */
}

void gv_print(const char *s) { sh_call(SYS_WRITE0, (void *)(uintptr_t)s); }

void gv_report(const char *name, unsigned tick, int index, float got, float want, unsigned ulp)
{
    (void)name; (void)tick; (void)index; (void)got; (void)want; (void)ulp;
}

void gv_exit(int status)
{
    /* ADP_Stopped_ApplicationExit with the status: SYS_EXIT_EXTENDED carries both on 32-bit ARM */
    uint32_t args[2] = {0x20026u, (uint32_t)status};
    sh_call(SYS_EXIT_EXTENDED, (void *)args);
    for (;;) {
    }
}

int gv_args(char *buf, size_t n)
{
    uint32_t args[2] = {(uint32_t)(uintptr_t)buf, (uint32_t)n};
    if (sh_call(SYS_GET_CMDLINE, args) != 0) return -1;
    /* the command line is "kernel-name arg": keep the last word */
    char *last = buf;
    for (char *p = buf; *p; p++)
        if (*p == ' ') last = p + 1;
    memmove(buf, last, strlen(last) + 1);
    return 0;
}

int golden_main(void);
int main(void) { return golden_main(); }
