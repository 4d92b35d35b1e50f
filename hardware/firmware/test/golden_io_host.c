/* golden_io on a hosted C library */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "golden_io.h"

static FILE *files[4];
static const char *arg_path;

int gv_open(const char *path)
{
    for (int i = 0; i < 4; i++)
        if (!files[i]) {
            files[i] = fopen(path, "rb");
            return files[i] ? i : -1;
        }
    return -1;
}

long gv_read(int fd, void *buf, size_t n) { return (long)fread(buf, 1, n, files[fd]); }
void gv_print(const char *s) { fputs(s, stdout); fflush(stdout); }
void gv_exit(int status) { exit(status); }

int gv_args(char *buf, size_t n)
{
    if (!arg_path || strlen(arg_path) + 1 > n) return -1;
    strcpy(buf, arg_path);
    return 0;
}

void gv_report(const char *name, unsigned tick, int index, float got, float want, unsigned ulp)
{
    static int shown;
    if (!getenv("GOLDEN_VERBOSE") || shown >= atoi(getenv("GOLDEN_VERBOSE"))) return;
    shown++;
    printf("  tick %u %s[%d]: got %a want %a (%u ulp)\n", tick, name, index, (double)got, (double)want, ulp);
}

int golden_main(void);

int main(int argc, char **argv)
{
    arg_path = argc > 1 ? argv[1] : NULL;
    return golden_main();
}
