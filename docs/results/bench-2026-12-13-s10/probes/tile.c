/* One 14 x 32 AVX-512 tile over k = 200 in L1, the shape of src/nn/gemm.rs tile512, in C:
 *   gcc -O3 -march=native -DMASKED=0|1 -DPREF=0|1 -DMASK2=0xffff tile.c -o tile && ./tile
 * (MASKED: masked loads of B with every lane set; PREF: the two B prefetches 16 rows ahead). */
#include <immintrin.h>
#include <stdio.h>
#include <time.h>
static double now(){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec+t.tv_nsec*1e-9;}
#ifndef MR
#define MR 14
#endif
#ifndef NV
#define NV 2
#endif
float A[256*256] __attribute__((aligned(64))), B[256*256] __attribute__((aligned(64))), C[256*256] __attribute__((aligned(64)));
__attribute__((noinline)) void tile(float*c,const float*a,int lda,const float*b,int ldb,int k){
  __m512 acc[MR][NV]; __mmask16 m[2]={0xffff,(__mmask16)MASK2};
  for(int r=0;r<MR;r++)for(int v=0;v<NV;v++)acc[r][v]=_mm512_setzero_ps();
  for(int p=0;p<k;p++){
    __m512 bv[NV]; if(PREF){_mm_prefetch((const char*)(b+(p+16)*ldb),_MM_HINT_T0); _mm_prefetch((const char*)(b+(p+16)*ldb+16),_MM_HINT_T0);}
    for(int v=0;v<NV;v++) bv[v]=MASKED? _mm512_maskz_loadu_ps(m[v],b+p*ldb+16*v):_mm512_loadu_ps(b+p*ldb+16*v);
    #pragma GCC unroll 32
    for(int r=0;r<MR;r++){ __m512 x=_mm512_set1_ps(a[r*lda+p]);
      for(int v=0;v<NV;v++) acc[r][v]=_mm512_fmadd_ps(x,bv[v],acc[r][v]);}
  }
  for(int r=0;r<MR;r++)for(int v=0;v<NV;v++)_mm512_storeu_ps(c+r*ldb+16*v,acc[r][v]);
}
int main(){
  for(int i=0;i<256*256;i++){A[i]=(i%7)*0.1f;B[i]=(i%5)*0.1f;}
  int k=200, ldb=NV*16; long reps=2000000;
  for(int rep=0;rep<3;rep++){
  double t=now();
  for(long n=0;n<reps;n++) tile(C,A,k,B,ldb,k);
  double dt=now()-t;
  printf("MR=%d NV=%d: %.1f GFLOP/s\n",MR,NV, reps*2.0*MR*NV*16*k/dt/1e9);}
}
