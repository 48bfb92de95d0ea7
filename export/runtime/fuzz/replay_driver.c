/* Runs LLVMFuzzerTestOneInput once on every file of the folders or files given (no mutation):
 * the seeds and any crash inputs stay checked on every build, with any compiler. */
#define _POSIX_C_SOURCE 200809L
#include <dirent.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static long replay_file(const char *path)
{
    FILE *f = fopen(path, "rb");
    unsigned char *buf;
    long n;
    if (!f) return 0;
    buf = (unsigned char *)malloc(1 << 20);
    if (!buf) {
        fclose(f);
        return 0;
    }
    n = (long)fread(buf, 1, 1 << 20, f);
    fclose(f);
    LLVMFuzzerTestOneInput(buf, (size_t)n);
    free(buf);
    return 1;
}

int main(int argc, char **argv)
{
    long files = 0;
    int i;
    for (i = 1; i < argc; ++i) {
        struct stat sb;
        if (stat(argv[i], &sb) != 0) continue;
        if (S_ISDIR(sb.st_mode)) {
            DIR *d = opendir(argv[i]);
            struct dirent *e;
            while (d && (e = readdir(d)) != NULL) {
                char path[4096];
                if (e->d_name[0] == '.') continue;
                snprintf(path, sizeof path, "%s/%s", argv[i], e->d_name);
                files += replay_file(path);
            }
            if (d) closedir(d);
        } else {
            files += replay_file(argv[i]);
        }
    }
    printf("replayed %ld inputs\n", files);
    return files > 0 ? 0 : 1;
}
